import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lgs_mi.cli import main
from lgs_mi.demo import REPO_SCENE, DemoConfig

LGS = [sys.executable, "-m", "lgs_mi.cli"]


def test_validate_renderer_writes_json(tmp_path):
    js = tmp_path / "v.json"
    rc = main(["validate", "renderer", "--families", "random_cloud", "three_layers", "--seeds", "1", "--json", str(js)])
    assert rc == 0
    d = json.loads(js.read_text())
    assert d["pass"] and set(d["families"]) == {"random_cloud", "three_layers"}
    run = d["families"]["random_cloud"]["runs"][0]
    # one gradient per (output, parameter group) pair
    assert len(run["grad"]) == 7 * 5 and "distortion/means" in run["grad"]
    assert d["tolerances"]["forward"]["rgb"] == 1e-4


def test_unknown_family_is_a_clear_error(capsys):
    assert main(["validate", "renderer", "--families", "nope"]) == 2
    assert "unknown scene families" in capsys.readouterr().err


def test_a_list_option_given_twice_keeps_both_and_replaces_its_default():
    from lgs_mi.cli import _parser
    a = _parser().parse_args(["decompose", "d", "-o", "r", "--set", "stage4.iterations=300", "stage1.K=32",
                              "--set", "stage4.hold_unseen=all"])
    assert a.set == ["stage4.iterations=300", "stage1.K=32", "stage4.hold_unseen=all"]
    assert _parser().parse_args(["decompose", "d", "-o", "r"]).set == []
    assert _parser().parse_args(["repose", "r", "-o", "o"]).pose == ["arms_raised", "seated_bend"]
    assert _parser().parse_args(["repose", "r", "-o", "o", "--pose", "t_pose", "--pose", "walking"]).pose == \
        ["t_pose", "walking"]
    assert _parser().parse_args(["tryon", "--body", "b", "--garment", "g", "-o", "o", "--pose"]).pose == []
    assert _parser().parse_args(["batch", "tryon", "--bodies", "a", "--bodies", "b", "--garments", "c", "-o", "o"]
                                ).bodies == ["a", "b"]
    assert _parser().parse_args(["validate", "renderer"]).mutants is None
    assert _parser().parse_args(["validate", "renderer", "--mutants"]).mutants == []


def test_view_command_writes_images(tmp_path):
    from lgs_mi.shapes import humanoid
    body, garment = humanoid(2000)
    body.save_ply(tmp_path / "b.ply")
    garment.save_ply(tmp_path / "g.ply")
    out = tmp_path / "r.png"
    assert main(["view", str(tmp_path / "b.ply"), str(tmp_path / "g.ply"), "-o", str(out), "--size", "48", "40"]) == 0
    from PIL import Image
    img = np.asarray(Image.open(out))
    assert img.shape == (40, 48, 3)
    assert (img < 250).any() and (tmp_path / "r_labels.png").is_file()


def test_view_command_reports_a_bad_ply(tmp_path, capsys):
    bad = tmp_path / "bad.ply"
    bad.write_text("hello")
    assert main(["view", str(bad), "-o", str(tmp_path / "x.png")]) == 2
    assert "bad.ply" in capsys.readouterr().err


def test_demo_scene_file_matches_config():
    cfg = DemoConfig.from_yaml(REPO_SCENE)
    assert cfg.subject == "humanoid" and cfg.K >= 1
    q = cfg.quick()
    assert q.surfels <= cfg.surfels and q.validation_seeds == 1


def test_demo_config_rejects_unknown_keys(tmp_path):
    p = tmp_path / "d.yaml"
    p.write_text("surfels: 1000\nbogus: 1\n")
    with pytest.raises(ValueError, match="bogus"):
        DemoConfig.from_yaml(p)


def test_console_script_help():
    r = subprocess.run(LGS + ["--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "demo" in r.stdout and "validate" in r.stdout


def test_scan_command_exports_and_refuses_to_overwrite(tmp_path, capsys):
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "scan"
    assert main(["scan", str(root / "scenes" / "tiny.yaml"), "-o", str(out)]) == 0
    info = json.loads((out / "scan.json").read_text())
    assert [l["label"] for l in info["layers"]] == [1, 3, 2]
    assert main(["scan", str(root / "scenes" / "tiny.yaml"), "-o", str(out)]) == 2
    assert "holds a different lgs-mi scan; use --force" in capsys.readouterr().err
    assert main(["scan", str(root / "scenes" / "tiny.yaml"), "-o", str(out), "--force"]) == 0


def test_colmap_export_import_round_trip(tmp_path, capsys):
    import json

    import numpy as np

    from lgs_mi.render import Camera
    cams = [Camera.look_at([3 * np.sin(a), -3 * np.cos(a), 1.2], [0, 0, 1], width=80, height=60, fov_y_deg=40)
            for a in np.linspace(0, 6, 8)]
    tf = {"w": 80, "h": 60, "frames": [{**c.to_nerf(), "file_path": f"images/v{i}.png"} for i, c in enumerate(cams)]}
    (tmp_path / "t.json").write_text(json.dumps(tf))
    assert main(["colmap", "export", str(tmp_path / "t.json"), "-o", str(tmp_path / "m"), "--text"]) == 0
    assert (tmp_path / "m" / "images.txt").is_file()
    assert main(["colmap", "import", str(tmp_path / "m"), "-o", str(tmp_path / "back.json")]) == 0
    back = json.loads((tmp_path / "back.json").read_text())
    got = {f["file_path"]: np.array(f["transform_matrix"]) for f in back["frames"]}
    for f in tf["frames"]:
        assert np.allclose(got[f["file_path"]], f["transform_matrix"], atol=1e-9)
    assert main(["colmap", "import", str(tmp_path), "-o", str(tmp_path / "x.json")]) == 2
    assert "not a COLMAP model" in capsys.readouterr().err


def test_prior_commands_render_train_sample(tmp_path, capsys):
    """render-data → train → sample, end to end at 32² with a few steps; a missing weights file is a clear error."""
    data, w = tmp_path / "pd", tmp_path / "w.safetensors"
    assert main(["prior", "render-data", "-o", str(data), "--subjects", "2", "--views", "2",
                 "--resolution", "32"]) == 0
    assert main(["prior", "train", str(data), "-o", str(w), "--steps", "2", "--batch", "2", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert "held-out ε-MSE" in out and w.is_file()
    grid = tmp_path / "g.png"
    assert main(["prior", "sample", "--prompt", "a photo of a man wearing blue shorts", "--weights", str(w),
                 "--views", "2", "--per-view", "1", "--steps", "2", "-o", str(grid)]) == 0
    from PIL import Image
    assert Image.open(grid).size == (64, 64)        # 2 views × 32 px; skeleton row + 1 sample row
    assert main(["prior", "sample", "--prompt", "x", "--weights", str(tmp_path / "none.safetensors"),
                 "-o", str(grid)]) == 2
    assert "no embedded prior weights" in capsys.readouterr().err
