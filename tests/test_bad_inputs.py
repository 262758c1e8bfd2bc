"""The bad-input corpus: every kind of input the CLI reads, broken the ways users break them.

Each case runs the real command line (``lgs_mi.cli.main``, in this process) and asserts a non-zero exit, a message
that names the input and the problem, no traceback, and that no file outside the command's own output changed
(checksums of the whole case folder before and after).
"""
import hashlib
import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lgs_mi.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _tree(folder: Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _run(argv, capsys, watch: Path):
    before = _tree(watch)
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:          # argparse errors
        rc = e.code
    out = capsys.readouterr()
    assert "Traceback" not in out.err + out.out
    assert _tree(watch) == before, "a file outside the command's output changed"
    return rc, out.err + out.out


# ---- datasets -------------------------------------------------------------------------------------------
def _tf(d):
    return json.loads((d / "transforms.json").read_text())


def _set_tf(d, tf):
    (d / "transforms.json").write_text(json.dumps(tf))


def _edit_frame(key, fn, i=2):
    def go(d):
        tf = _tf(d)
        tf["frames"][i][key] = fn(tf["frames"][i][key])
        _set_tf(d, tf)
    return go


def _swap_poses(d):
    tf = _tf(d)
    a, b = tf["frames"][2], tf["frames"][3]
    a["transform_matrix"], b["transform_matrix"] = b["transform_matrix"], a["transform_matrix"]
    _set_tf(d, tf)


def _mask(i=2):
    return lambda d: d / _tf(d)["frames"][i]["mask_path"]


def _image(i=2):
    return lambda d: d / _tf(d)["frames"][i]["file_path"]


def _rewrite_mask(fn):
    def go(d):
        p = _mask()(d)
        Image.fromarray(fn(np.asarray(Image.open(p)))).save(p)
    return go


def _truncate(path_of, keep=0.5):
    def go(d):
        p = path_of(d)
        b = p.read_bytes()
        p.write_bytes(b[:int(len(b) * keep)])
    return go


def _rgb_only(d):
    p = _image()(d)
    Image.open(p).convert("RGB").save(p)


def _drop_key(key):
    def go(d):
        tf = _tf(d)
        del tf["frames"][2][key]
        _set_tf(d, tf)
    return go


def _no_test_frames(d):
    tf = _tf(d)
    tf["test_frames"] = []
    _set_tf(d, tf)


def _other_mask(d):
    tf = _tf(d)
    shutil.copy(d / tf["frames"][5]["mask_path"], d / tf["frames"][2]["mask_path"])


DATASET_CASES = {
    "focal_length_of_one_frame": (_edit_frame("fl_x", lambda v: v * 1.05), r"train frame 2 .*intrinsics"),
    "principal_point_shifted": (_edit_frame("cx", lambda v: v + 2), r"train frame 2 .*intrinsics"),
    "two_poses_swapped": (_swap_poses, r"train frame [23] .*camera disagrees with the scene"),
    "labels_swapped": (_rewrite_mask(lambda m: np.where(m == 1, 2, np.where(m == 2, 1, m)).astype(np.uint8)),
                       r"train frame 2 .*own label"),
    "all_background_mask": (_rewrite_mask(lambda m: np.zeros_like(m)), r"train frame 2 .*all background"),
    "unknown_label": (_rewrite_mask(lambda m: np.where(m == 1, 7, m).astype(np.uint8)), r"labels \[7\] not in labels.json"),
    "mask_of_another_frame": (_other_mask, r"train frame 2 .*(alpha disagree|own label|camera disagrees)"),
    "mask_wrong_size": (_rewrite_mask(lambda m: m[:-4]), r"train frame 2 .*must be one channel of 48x48"),
    "rgb_without_alpha": (_rgb_only, r"train frame 2 .*no alpha channel"),
    "truncated_png": (_truncate(_image()), r"train frame 2 .*image .* cannot be decoded"),
    "truncated_mask": (_truncate(_mask()), r"train frame 2 .*mask .* cannot be decoded"),
    "empty_mask": (_truncate(_mask(), 0.0), r"train frame 2 .*mask .* cannot be decoded"),
    "frame_without_file_path": (_drop_key("file_path"), r"train frame 2: no 'file_path'"),
    "missing_depth": (lambda d: (d / _tf(d)["frames"][2]["depth_path"]).unlink(), r"train frame 2 .*depth .* missing"),
    "truncated_depth": (_truncate(lambda d: d / _tf(d)["frames"][2]["depth_path"]), r"depth .* cannot be read"),
    "no_test_frames": (_no_test_frames, r"transforms.json: 'test_frames' must be a non-empty list"),
    "transforms_not_json": (lambda d: (d / "transforms.json").write_text("{\"w\": 48,"), r"transforms.json: not valid JSON"),
    "labels_without_labels": (lambda d: (d / "labels.json").write_text("{\"layers\": {}}"), r"labels.json: needs 'labels'"),
    "labels_not_integers": (lambda d: (d / "labels.json").write_text("{\"labels\": {\"skin\": 1}}"),
                            r"labels.json: 'labels' keys must be integer"),
    "no_dataset_json": (lambda d: (d / "dataset.json").unlink(), r"missing dataset.json"),
}


@pytest.mark.parametrize("case", sorted(DATASET_CASES))
def test_a_broken_dataset_is_named_by_check_and_refused_by_train(case, tiny_dataset, tmp_path, capsys):
    fn, want = DATASET_CASES[case]
    d = tmp_path / "ds"
    shutil.copytree(tiny_dataset, d)
    fn(d)
    rc, msg = _run(["dataset", "--check", d], capsys, tmp_path)
    assert rc != 0 and __import__("re").search(want, msg), msg
    rc, msg = _run(["train", "stage1", "--data", d, "-o", tmp_path / "run", "--preset", "quick"], capsys, d)
    assert rc == 2 and str(d) in msg, msg
    assert not (tmp_path / "run" / "checkpoint.npz").exists()


# ---- scene specs: `lgs-mi dataset SPEC -o OUT` ---------------------------------------------------------------
SPEC = ("name: bad\nseed: 1\nsubject: {phenotype: male, pose: canonical}\n"
        "garments:\n  - kind: tshirt\n    texture: {pattern: solid, color: \"#ff0000\"}\n"
        "render: {resolution: 32, azimuths: 2, elevations_deg: [0]}\n")
SPEC_CASES = {
    "azimuths_a_string": (SPEC.replace("azimuths: 2", "azimuths: \"4\""), r"render.azimuths: '4' is a string"),
    "elevations_a_number": (SPEC.replace("elevations_deg: [0]", "elevations_deg: 20"), r"render.elevations_deg: 20"),
    "seed_not_a_number": (SPEC.replace("seed: 1", "seed: abc"), r"seed: 'abc' is a string, not an integer"),
    "texture_a_word": (SPEC.replace("texture: {pattern: solid, color: \"#ff0000\"}", "texture: red"),
                       r"garments\[0\].texture: expected a mapping"),
    "garments_names_only": (SPEC.split("garments:")[0] + "garments: [tshirt]\n", r"garments\[0\]: expected a mapping"),
    "misspelt_subject_key": (SPEC.replace("phenotype: male", "phenotpye: male"), r"subject: unknown keys \['phenotpye'\]"),
    "misspelt_garment_key": (SPEC.replace("  - kind: tshirt\n", "  - kind: tshirt\n    loosenes: 0.01\n"),
                             r"garments\[0\].loosenes: unknown key"),
    "colour_a_name": (SPEC.replace("\"#ff0000\"", "red"), r"texture.color: 'red' is not an sRGB hex colour"),
    "resolution_too_small": (SPEC.replace("resolution: 32", "resolution: 4"), r"render.resolution: 4 is out of range"),
    "fov_out_of_range": (SPEC.replace("azimuths: 2", "azimuths: 2, fov_y_deg: 300"), r"render.fov_y_deg: 300"),
    "unknown_pose": (SPEC.replace("pose: canonical", "pose: moonwalk"), r"subject.pose: unknown pose 'moonwalk'"),
    "skin_tone_out_of_range": (SPEC.replace("pose: canonical}", "pose: canonical, skin_tone: 3}"),
                               r"subject.skin_tone: 3 is out of range"),
    "not_yaml": ("name: [unclosed\n", r"not valid YAML"),
    "a_list": ("- name: x\n", r"expected a mapping"),
}


@pytest.mark.parametrize("case", sorted(SPEC_CASES))
def test_a_broken_scene_spec_is_named_before_work(case, tmp_path, capsys):
    text, want = SPEC_CASES[case]
    spec = tmp_path / "in" / "scene.yaml"
    spec.parent.mkdir()
    spec.write_text(text)
    rc, msg = _run(["dataset", spec, "-o", tmp_path / "out"], capsys, spec.parent)
    assert rc == 2 and str(spec) in msg and __import__("re").search(want, msg), msg
    assert not (tmp_path / "out").exists()


# ---- configs: --set, --config ---------------------------------------------------------------------------
SET_CASES = {
    "checkpoint_every=0": r"--set checkpoint_every=0: checkpoint_every: 0 is out of range; allowed: an integer >= 1",
    "eval_every=0": r"eval_every: 0 is out of range",
    "surfels=0": r"surfels: 0 is out of range",
    "iterations=abc": r"cannot read 'abc' as an integer",
    "background=blue": r"background: 'blue' is not allowed; allowed: one of 'white', 'black', 'random'",
    "iterationz=3": r"iterationz: unknown key",
    "guidance.t_range=0.9,0.1": r"guidance.t_range: \[0.9, 0.1\] must be increasing",
    "lr.sh=-1": r"lr.sh: -1.0 is out of range",
    "K=nan": r"cannot read 'nan' as an integer",
}


@pytest.mark.parametrize("ov", sorted(SET_CASES))
def test_a_bad_setting_is_named_before_training(ov, tiny_dataset, tmp_path, capsys):
    rc, msg = _run(["train", "stage1", "--data", tiny_dataset, "-o", tmp_path / "run", "--preset", "quick",
                    "--set", ov], capsys, tiny_dataset)
    assert rc == 2 and __import__("re").search(SET_CASES[ov], msg), msg
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("text,want", [
    ("iterations: \"10\"\n", r"iterations: '10' is a string, not an integer"),
    ("loss: 3\n", r"loss: expected a mapping"),
    ("lr: {sh: [1]}\n", r"lr.sh: \[1\] is a list, not a number"),
    ("[1, 2]\n", r"expected a mapping of stage settings"),
    ("iterations: [\n", r"not valid YAML"),
])
def test_a_bad_config_file_is_named(text, want, tiny_dataset, tmp_path, capsys):
    cfg = tmp_path / "in" / "cfg.yaml"
    cfg.parent.mkdir()
    cfg.write_text(text)
    rc, msg = _run(["train", "stage1", "--data", tiny_dataset, "-o", tmp_path / "run", "--config", cfg], capsys,
                   cfg.parent)
    assert rc == 2 and str(cfg) in msg and __import__("re").search(want, msg), msg


def test_bad_decomposition_and_demo_settings(tiny_dataset, tmp_path, capsys, monkeypatch):
    for ov, want in (("stage2.K=0", r"stage2|K: 0 is out of range"), ("mesh_resolution=abc", r"mesh_resolution"),
                     ("stage5.K=3", r"expected stageN.KEY=V")):
        rc, msg = _run(["decompose", tiny_dataset, "-o", tmp_path / "run", "--set", ov], capsys, tiny_dataset)
        assert rc == 2 and __import__("re").search(want, msg), msg
    # stage 2's or 3's missing prior weights (or a prior for stage 4, which has no SDS) stop the decomposition before stage 1, not after it
    monkeypatch.delenv("LGS_MI_SD_PATH", raising=False)
    for ov, want in (("stage2.guidance.prior=sd", r"stage2.guidance.prior=sd: Stable Diffusion guidance needs local"),
                     ("stage3.guidance.embedded_path=" + str(tmp_path / "none.safetensors"),
                      r"stage3.guidance.prior=embedded: .*none.safetensors: no embedded prior weights file"),
                     ("stage4.guidance.prior=embedded", r"stage4.guidance.prior=embedded: stage 4 has no SDS term")):
        extra = ["stage3.guidance.prior=embedded"] if "stage3" in ov else []
        rc, msg = _run(["decompose", tiny_dataset, "-o", tmp_path / "run", "--preset", "quick", "--set", ov, *extra],
                       capsys, tiny_dataset)
        assert rc == 2 and __import__("re").search(want, msg), msg
        assert not (tmp_path / "run" / "stage1").exists()
    demo = tmp_path / "in" / "demo.yaml"
    demo.parent.mkdir()
    for text, want in (("dataset_scene: nosuch\n", r"dataset_scene: no scene 'nosuch'"),
                       ("surfels: many\n", r"surfels: 'many' is a string"),
                       ("decompose_set: [stage2.K=0]\n", r"K: 0 is out of range"),
                       ("repose: [moonwalk]\n", r"moonwalk")):
        demo.write_text(text)
        rc, msg = _run(["demo", "-o", tmp_path / "demo", "--config", demo], capsys, demo.parent)
        assert rc == 2 and __import__("re").search(want, msg), msg


# ---- weights ------------------------------------------------------------------------------------------------
def _weights_cases(tmp):
    from safetensors.torch import load_file, save_file
    import torch
    from lgs_mi.guidance.embedded import WEIGHTS
    from safetensors import safe_open
    with safe_open(str(WEIGHTS), "pt") as f:
        meta = f.metadata()
    good = load_file(str(WEIGHTS))
    out = {}
    (tmp / "empty.safetensors").write_bytes(b"")
    out["empty"] = (tmp / "empty.safetensors", r"not a readable safetensors file")
    (tmp / "truncated.safetensors").write_bytes(WEIGHTS.read_bytes()[:100000])
    out["truncated"] = (tmp / "truncated.safetensors", r"not a readable safetensors file")
    (tmp / "random.safetensors").write_bytes(np.random.default_rng(0).bytes(5000))
    out["random"] = (tmp / "random.safetensors", r"not a readable safetensors file")
    save_file({"encoder.weight": torch.zeros(4, 4)}, str(tmp / "other.safetensors"), metadata=meta)
    out["another_architecture"] = (tmp / "other.safetensors", r"another architecture .* tensors missing")
    cfg = json.loads(meta["config"])
    save_file(good, str(tmp / "key.safetensors"), metadata={**meta, "config": json.dumps({**cfg, "widht": 3})})
    out["unknown_config_key"] = (tmp / "key.safetensors", r"metadata config\): widht: unknown key")
    nan = dict(good)
    k = sorted(nan)[3]
    nan[k] = nan[k].clone()
    nan[k].view(-1)[0] = float("nan")
    save_file(nan, str(tmp / "nan.safetensors"), metadata=meta)
    out["nan"] = (tmp / "nan.safetensors", r"weight tensors hold NaN/inf")
    return out


def test_broken_prior_weights_are_named_on_load(tmp_path, capsys):
    tmp = tmp_path / "w"
    tmp.mkdir()
    for name, (path, want) in _weights_cases(tmp).items():
        rc, msg = _run(["prior", "sample", "--prompt", "a man", "--weights", path, "-o", tmp_path / "g.png",
                        "--steps", "2", "--views", "1", "--per-view", "1"], capsys, tmp)
        assert rc == 2 and str(path) in msg and __import__("re").search(want, msg), (name, msg)
        assert not (tmp_path / "g.png").exists()


# ---- other files the CLI reads --------------------------------------------------------------------------------
def test_broken_files_are_named(tiny_dataset, tmp_path, capsys):
    d = tmp_path / "in"
    d.mkdir()
    (d / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n")
    (d / "junk.ply").write_bytes(b"\x00\x01 not a ply")
    (d / "pose.yaml").write_text("arms: [1, 2\n")
    (d / "pose2.yaml").write_text("{not_a_bone: [0, 0, 10]}\n")
    (d / "cams.json").write_text("{\"frames\": 3}")
    (d / "model").mkdir()
    cases = [
        (["view", d / "bad.ply", "-o", tmp_path / "v.png"], r"bad.ply: not a readable PLY file"),
        (["view", d / "junk.ply", "-o", tmp_path / "v.png"], r"junk.ply: not a readable PLY file"),
        (["view", d / "missing.ply", "-o", tmp_path / "v.png"], r"missing.ply: no such surfel PLY file"),
        (["repose", tmp_path / "norun", "--pose", d / "pose.yaml", "-o", tmp_path / "r"], r"pose.yaml: not valid"),
        (["repose", tmp_path / "norun", "--pose", d / "pose2.yaml", "-o", tmp_path / "r"], r"pose2.yaml: .*not_a_bone"),
        (["repose", tmp_path / "norun", "--pose", "moonwalk", "-o", tmp_path / "r"], r"moonwalk"),
        (["colmap", "import", d / "model", "-o", tmp_path / "t.json"], r"model: not a COLMAP model"),
        (["render", d / "junk.ply", "-o", tmp_path / "r"], r"junk.ply"),
        (["export", tmp_path / "norun", "--format", "mesh", "-o", tmp_path / "m.obj"], r"norun"),
    ]
    for argv, want in cases:
        rc, msg = _run(argv, capsys, d)
        assert rc == 2 and __import__("re").search(want, msg), (argv, msg)


def test_a_damaged_checkpoint_is_named_on_resume(tiny_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    sets = ["iterations=2", "surfels=500", "eval_every=2", "checkpoint_every=1", "eval_views=1", "grid_resolution=16"]
    assert main(["train", "stage1", "--data", str(tiny_dataset), "-o", str(run), "--preset", "quick",
                 "--set", *sets]) == 0
    capsys.readouterr()
    ck = run / "checkpoint.npz"
    for damage in (lambda b: b[: len(b) // 2], lambda b: b"", lambda b: b"PK\x03\x04" + b[4:100]):
        ck.write_bytes(damage(ck.read_bytes()) if ck.stat().st_size else b"")
        rc, msg = _run(["train", "stage1", "--data", tiny_dataset, "-o", run, "--preset", "quick", "--set", *sets,
                        "--resume"], capsys, tiny_dataset)
        assert rc == 2 and "checkpoint.npz is damaged" in msg, msg


def test_a_real_subprocess_exits_non_zero_without_a_traceback(tmp_path):
    import subprocess
    import sys
    spec = tmp_path / "s.yaml"
    spec.write_text(SPEC.replace("seed: 1", "seed: abc"))
    r = subprocess.run([sys.executable, "-m", "lgs_mi.cli", "dataset", str(spec), "-o", str(tmp_path / "o")],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "seed: 'abc'" in r.stderr, r.stderr


def test_broken_photos_and_cameras_are_named_before_work(tiny_dataset, tmp_path, capsys):
    """``lgs-mi preprocess``: a truncated photo or mask, a mask of another size, a cameras file that is not a
    transforms.json — named before COLMAP or the body fit start, and no output (nor OUT.partial) is left."""
    tf = _tf(tiny_dataset)
    src = tmp_path / "in"
    for sub in ("images", "masks"):
        (src / sub).mkdir(parents=True)
    for f in tf["frames"][:6]:
        name = Path(f["file_path"]).name
        Image.open(tiny_dataset / f["file_path"]).convert("RGB").save(src / "images" / name)
        shutil.copy(tiny_dataset / f["mask_path"], src / "masks" / name)
    first = sorted((src / "images").iterdir())[0]
    (src / "cams.json").write_text("{\"frames\": 3}")
    (src / "cams2.json").write_text("{\"w\": 48, \"h\": 48, \"frames\": [{\"file_path\": \"a.png\"}]}")
    out = tmp_path / "ds"
    base = ["preprocess", src / "images", "--masks", src / "masks", "-o", out, "--test-every", "3"]
    for argv, want in ((base + ["--camera-distance", "2.5", "--test-every", "0"], r"--test-every 0 holds out no image"),
                       (base + ["--cameras", src / "cams.json"], r"cams.json: needs 'frames'"),
                       (base + ["--cameras", src / "cams2.json"], r"cams2.json: frames\[0\]: .*transform_matrix"),
                       (base + ["--cameras", src / "none.json"], r"none.json: file not found")):
        rc, msg = _run(argv, capsys, src)
        assert rc == 2 and __import__("re").search(want, msg), msg
    data = first.read_bytes()
    first.write_bytes(data[: len(data) // 3])
    rc, msg = _run(base + ["--camera-distance", "2.5"], capsys, src)
    assert rc == 2 and first.name in msg and "cannot be decoded" in msg, msg
    first.write_bytes(data)
    mask = src / "masks" / first.name
    Image.fromarray(np.zeros((20, 20), np.uint8)).save(mask)
    rc, msg = _run(base + ["--camera-distance", "2.5"], capsys, src)
    assert rc == 2 and "but mask (20, 20)" in msg, msg
    assert not out.exists() and not out.with_name("ds.partial").exists()
