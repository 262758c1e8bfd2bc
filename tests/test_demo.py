import json

import numpy as np

from lgs_mi.demo import DemoConfig, run_demo


def test_demo_runs_end_to_end_and_reports(tmp_path):
    cfg = DemoConfig(surfels=3000, views=2, resolution=64, validation_seeds=1, fit_surfels=1500, fit_views=2,
                     fit_resolution=64, fit_iterations=15, dataset_scene="tiny", dataset_resolution=48,
                     decompose_set=[f"{st}.{k}" for st in ("stage1", "stage2", "stage3") for k in
                                    ("iterations=20", "eval_every=20", "checkpoint_every=20", "surfels=2000",
                                     "eval_views=2", "grid_resolution=48", "guidance.prior=none")],
                     mesh_resolution=96, repose=["arms_raised"], tryon=True,
                     tryon_scene="tiny_female", tryon_resolution=48)
    s = run_demo(tmp_path, cfg, progress=None)
    assert s["validation"]["pass"]
    assert s["fit"]["psnr"][-1] > s["fit"]["psnr"][0] + 3.0, s["fit"]["psnr"]
    assert s["fit"]["proxy_builds"] >= cfg.fit_iterations  # the surfels move, so proxies follow them
    html = (tmp_path / "report.html").read_text()
    assert "Renderer cross-check" in html and "view_00_rgb.png" in html and "contact_sheet.png" in html
    assert "Where the time went" in html
    assert html.index("At a glance") < html.index("Renderer cross-check") and "overview.png" in html
    assert s["dataset"]["check_ok"] and s["dataset"]["checks"] == {"shorts_body_penetrations": 0,
                                                                "tshirt_body_penetrations": 0}
    assert json.loads((tmp_path / "summary.json").read_text())["pass"] is True
    steps = s["step_seconds"]       # where the demo's time went, step by step, adding up to its wall time
    assert list(steps) == ["cross_check", "showcase", "smoke_fit", "dataset", "decompose", "repose", "tryon"]
    assert abs(sum(steps.values()) - s["elapsed_s"]) < 0.05 * s["elapsed_s"] and min(steps.values()) > 0
    assert s["stage1"]["iterations"] == 20 and "chamfer_mm" in s["mesh"] and s["mesh"]["garment_faces"] > 0
    assert "Mesh and garment extraction" in html and "decompose/stage1/canonical.png" in html
    assert "Decomposition: inner and outer layer" in html and "decompose/eval/layers_" in html
    assert 0 < s["decompose"]["layers"]["outer_iou"] <= 1
    assert set(s["repose"]) == {"capture", "arms_raised"} and 0 < s["repose"]["arms_raised"]["iou"] <= 1
    assert np.isfinite(s["repose"]["arms_raised"]["psnr_masked_capture_light"]) and s["repose"]["arms_raised"]["relit"]
    assert "Reposing" in html and "repose/walk.gif" in html
    assert set(s["tryon"]) == {"capture", "arms_raised"} and 0 < s["tryon"]["capture"]["iou"] <= 1
    assert s["tryon"]["arms_raised"]["relit"] and np.isfinite(s["tryon"]["arms_raised"]["psnr_masked_baked"])
    assert "Try-on: the garment of scenes/tiny.yaml on scenes/tiny_female.yaml" in html
    for f in ("views/view_01_labels.png", "fit/curve.png", "humanoid_body.ply", "validation_renderer.json",
              "decompose/stage1/report.html", "decompose/stage1/mesh/posed.ply", "decompose/stage1/mesh/view_0.png",
              "decompose/report.html", "decompose/layers/composite_posed.ply", "repose/turntable.gif",
              "repose/arms_raised/test_000.png", "tryon/report.html", "tryon/walk.gif", "overview.png"):
        assert (tmp_path / f).is_file(), f


def test_the_glance_section_takes_what_the_run_has(tmp_path):
    """The report's first section from a summary without a decomposition (``decompose_preset: ''``), and from one
    without the GT scores a photo dataset would lack: no error, no row for what the run did not measure, no
    overview picture where there is no decomposition."""
    from lgs_mi.demo import _glance
    base = {"validation": {"pass": True, "elapsed_s": 30.0}, "fit": {"psnr": [20.0, 30.0]}, "pass": True,
            "elapsed_s": 120.0}
    html = "".join(_glance(base, tmp_path).parts)
    assert "At a glance" in html and "PASS in 2.0 min" in html and "recomposed" not in html
    assert not (tmp_path / "overview.png").exists()
    bare = {**base, "stage1": {"final": {"psnr_masked": 29.0}}, "mesh": {},
            "decompose": {"composite": {"psnr_masked": 28.5}, "layers": {}, "body_under_garment": {}}}
    html = "".join(_glance(bare, tmp_path).parts)
    assert "28.50 dB" in html and "hid it" not in html and "body under" not in html
