import json

from lgs_mi.demo import DemoConfig, run_demo


def test_demo_runs_end_to_end_and_reports(tmp_path):
    cfg = DemoConfig(surfels=3000, views=2, resolution=64, validation_seeds=1, fit_surfels=1500, fit_views=2,
                     fit_resolution=64, fit_iterations=15, dataset_scene="tiny", dataset_resolution=48,
                     stage1_set=["iterations=30", "eval_every=30", "checkpoint_every=30", "surfels=2500",
                                 "densify.max_surfels=4000", "resolution_scale=1.0", "eval_views=3",
                                 "grid_resolution=48"], mesh_resolution=96)
    s = run_demo(tmp_path, cfg, progress=None)
    assert s["validation"]["pass"]
    assert s["fit"]["psnr"][-1] > s["fit"]["psnr"][0] + 3.0, s["fit"]["psnr"]
    assert s["fit"]["proxy_builds"] >= cfg.fit_iterations  # the surfels move, so proxies follow them
    html = (tmp_path / "report.html").read_text()
    assert "Renderer cross-check" in html and "view_00_rgb.png" in html and "contact_sheet.png" in html
    assert s["dataset"]["check_ok"] and s["dataset"]["checks"] == {"shorts_body_penetrations": 0,
                                                                "tshirt_body_penetrations": 0}
    assert json.loads((tmp_path / "summary.json").read_text())["pass"] is True
    assert s["stage1"]["iterations"] == 30 and "chamfer_mm" in s["mesh"] and s["mesh"]["garment_faces"] > 0
    assert "Mesh and garment extraction" in html and "stage1/canonical.png" in html
    for f in ("views/view_01_labels.png", "fit/curve.png", "humanoid_body.ply", "validation_renderer.json",
              "stage1/report.html", "stage1/mesh/posed.ply", "stage1/mesh/view_0.png"):
        assert (tmp_path / f).is_file(), f
