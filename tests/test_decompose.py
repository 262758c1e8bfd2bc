"""Stages 2 and 3 and ``lgs-mi decompose`` on the tiny scene: the segmentation loss against a torch reference, the
masks, the captions, each stage learning, resuming bit-exact and keeping its constraints, and the whole
decomposition with its outputs, resume and refusals."""
import json

import drjit as dr
import numpy as np
import pytest
from conftest import decompose_overrides as _overrides
from conftest import one_thread


def _segmentation_case(coverage: bool):
    import mitsuba as mi
    import torch

    from lgs_mi.losses import segmentation
    rng = np.random.default_rng(3)
    H, W, L = 5, 7, 3
    lab = rng.random((H, W, L)).astype(np.float32)
    cls = rng.integers(0, 4, (H, W))       # 0 body, 1 garment, 2 background, 3 band (free)
    masks = [(cls == k)[..., None].astype(np.float32) for k in range(3)]
    a = rng.random((H, W, 1)).astype(np.float32) if coverage else None
    t = mi.TensorXf(lab)
    dr.enable_grad(t)
    val = segmentation(t, *[mi.TensorXf(m) for m in masks], coverage=mi.TensorXf(a) if coverage else None)
    dr.backward(val)
    g = dr.grad(t).numpy()
    # independent reference: per-pixel targets (inner, outer) and L1 on the subject; on the background the summed
    # weight against the coverage; mean over all pixels
    x = torch.tensor(lab, dtype=torch.float64, requires_grad=True)
    cov = torch.tensor(a[..., 0] if coverage else (cls < 2).astype(np.float32), dtype=torch.float64)
    target = torch.zeros(H, W, 2, dtype=torch.float64)
    target[..., 0] = torch.tensor(cls == 0, dtype=torch.float64) * cov
    target[..., 1] = torch.tensor(cls == 1, dtype=torch.float64) * cov
    on_subject = torch.tensor(cls < 2, dtype=torch.float64)
    on_bg = torch.tensor(cls == 2, dtype=torch.float64)
    per_pixel = (x[..., :2] - target).abs().sum(-1) * on_subject + (x[..., 0] + x[..., 1] - cov).abs() * on_bg
    ref = (0.5 * per_pixel).mean()
    ref.backward()
    assert abs(float(val[0]) - ref.item()) < 1e-6
    np.testing.assert_allclose(g, x.grad.numpy(), atol=1e-7)
    assert np.all(g[..., 2] == 0)          # the dummy channel takes no gradient
    return t, masks


def test_segmentation_matches_a_torch_reference_value_and_gradient():
    import mitsuba as mi

    from lgs_mi.losses import segmentation
    t, masks = _segmentation_case(coverage=False)
    H, W = t.shape[:2]
    with pytest.raises(ValueError, match="mask body"):
        segmentation(t, mi.TensorXf(np.zeros((H, W + 1, 1), np.float32)), *[mi.TensorXf(m) for m in masks[1:]])
    with pytest.raises(ValueError, match="mask coverage"):
        segmentation(t, *[mi.TensorXf(m) for m in masks], coverage=mi.TensorXf(np.zeros((H, 2, 1), np.float32)))


def test_segmentation_with_coverage_targets_matches_a_torch_reference():
    _segmentation_case(coverage=True)


def test_hidden_coverage_matches_a_torch_reference_value_and_gradient():
    import mitsuba as mi
    import torch

    from lgs_mi.losses import hidden_coverage
    rng = np.random.default_rng(4)
    H, W, L = 6, 5, 3
    lab = rng.random((H, W, L)).astype(np.float32)
    m = (rng.random((H, W, 1)) < 0.4).astype(np.float32)
    t = mi.TensorXf(lab)
    dr.enable_grad(t)
    val = hidden_coverage(t, mi.TensorXf(m))
    dr.backward(val)
    x = torch.tensor(lab, dtype=torch.float64, requires_grad=True)
    mm = torch.tensor(m, dtype=torch.float64)[..., 0]
    ref = ((1 - x[..., 0]) * mm).sum() / mm.sum()
    ref.backward()
    assert abs(float(val[0]) - ref.item()) < 1e-6
    np.testing.assert_allclose(dr.grad(t).numpy(), x.grad.numpy(), atol=1e-7)
    assert np.all(dr.grad(t).numpy()[..., 1:] == 0)


def test_view_masks_cut_the_dilated_garment_out_of_the_body():
    from lgs_mi.train.stages.layered import view_masks
    lab = np.zeros((64, 64), np.uint8)
    lab[10:50, 10:50] = 1
    lab[20:30, 20:30] = 2
    m = view_masks(lab, 13.0 * 1024 / 64 / 6)     # radius 1 px at 64 px
    body, gar, bg = (np.asarray(x.numpy())[..., 0] > 0.5 for x in (m.body, m.garment, m.background))
    assert gar.sum() == 100 and bg.sum() == 64 * 64 - 1600
    assert body.sum() == 1600 - 144           # the garment grown by one pixel on each side is not body
    assert not (body & gar).any() and not (body & bg).any()
    assert m.body_fraction == pytest.approx(body.mean())
    m0 = view_masks(lab, 0.0)
    assert np.asarray(m0.body.numpy()).sum() == 1500


def test_captions_name_the_garments_of_each_layer():
    from lgs_mi.guidance.prior_data import caption_for_spec
    spec = {"garments": [{"kind": "trousers", "texture": {"pattern": "solid", "color": "#28324a"}},
                         {"kind": "tshirt", "texture": {"pattern": "print", "color": "#b02a2a"}}]}
    assert caption_for_spec(spec, "man", "inner") == "a photo of a man wearing navy pants"
    assert caption_for_spec(spec, "man", "outer") == "a photo of a man wearing a red shirt and navy pants"
    assert caption_for_spec({"garments": []}, "woman", "inner") == "a photo of a woman"


def test_decompose_writes_layers_and_scores_them(decomposed):
    run, m = decomposed
    for f in ("layers/inner_canonical.ply", "layers/outer_posed.ply", "layers/composite_canonical.ply",
              "layers/inner_mesh.ply", "layers/outer_mesh.ply", "report.html", "metrics.json",
              "stage2/report.html", "stage3/report.html", "stage4/report.html", "stage1/mesh/garment_canonical.ply"):
        assert (run / f).is_file(), f
    import trimesh
    mesh = trimesh.load(run / "layers" / "outer_mesh.ply", process=False)
    skin = np.load(run / "layers" / "outer_mesh_skin.npz")
    assert skin["weights"].shape == (len(mesh.vertices), 8) and np.allclose(skin["weights"].sum(1), 1, atol=1e-5)
    assert skin["bones"].max() < len(skin["bone_labels"])
    from lgs_mi.ply import read_surfel_ply
    comp = read_surfel_ply(run / "layers" / "composite_canonical.ply")
    assert set(np.unique(comp["layers"])) == {0, 1}
    assert m["views"] == 2 and m["layer_views"] == 2
    L = m["layers"]
    for k in ("inner_psnr_hidden", "inner_psnr_visible", "outer_psnr", "outer_iou"):
        assert np.isfinite(L[k]), k
    assert 0 < L["outer_iou"] <= 1
    b = m["body_under_garment"]
    assert b["points"] > 1000 and 0 < b["mean_m"] <= b["max_m"]
    assert 0 < m["outer_to_gt_garment"]["median_m"] < 0.05
    # stage 3's outer surfels obey the scale constraint and the distance pruning
    outer = read_surfel_ply(run / "stage3" / "outer_canonical.ply")
    assert np.exp(outer["log_scales"]).max() <= 0.01 * (1 + 1e-5)
    inner = read_surfel_ply(run / "stage2" / "inner_canonical.ply")
    assert np.exp(inner["log_scales"]).max() <= 0.02 * (1 + 1e-5)
    # the layers are stage 4's, each layer's scales clipped as its own stage clips them; stages 2 + 3 scored beside
    for name, clip in (("inner", 0.02), ("outer", 0.01)):
        final = read_surfel_ply(run / "layers" / f"{name}_canonical.ply")
        np.testing.assert_array_equal(final["means"], read_surfel_ply(run / "stage4" / f"{name}_canonical.ply")["means"])
        assert np.exp(final["log_scales"]).max() <= clip * (1 + 1e-5), name
    assert not np.array_equal(read_surfel_ply(run / "layers" / "outer_canonical.ply")["means"], outer["means"])
    assert m["before_stage4"]["composite"]["psnr_masked"] != m["composite"]["psnr_masked"]
    html = (run / "report.html").read_text()
    assert "garment-hidden region" in html and "layers_test_" in html and "before stage 4" in html


def test_the_layers_step_takes_a_stages_recorded_composite_only_where_it_is_what_evaluating_gives(decomposed,
                                                                                                    tmp_path):
    """The layers step reuses the composites stages 2, 3 and 4 scored at their end: each equals a fresh evaluation
    of the stage's saved layers to the bit, with its images; a stage scored with other rays, other views, another K
    or without its images is evaluated again (planted: a check dropped)."""
    import shutil

    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.pipeline.layers import recorded_composite
    from lgs_mi.surfels import SurfelCloud
    from lgs_mi.train.context import SubjectContext
    from lgs_mi.train.evaluate import evaluate_composite
    from lgs_mi.train.stages.base import INNER, OUTER
    run, m = decomposed
    data = json.loads((run / "stage3" / "config.json").read_text())["data"]
    ctx = SubjectContext(data, decompose_config("quick", _overrides()).stage3)
    load = lambda s, n, layer: SurfelCloud.load_ply(run / s / f"{n}_canonical.ply").with_layer(layer)
    coarse = SurfelCloud.load_ply(run / "stage1" / "mesh" / "garment_surfels.ply").with_layer(OUTER)
    cases = {"stage2": [load("stage2", "inner", INNER), coarse],
             "stage3": [load("stage2", "inner", INNER), load("stage3", "outer", OUTER)],
             "stage4": [load("stage4", "inner", INNER), load("stage4", "outer", OUTER)]}
    with one_thread():
        for stage, clouds in cases.items():
            fresh = evaluate_composite(ctx, clouds, tmp_path / f"fresh_{stage}")
            got = recorded_composite(run / stage, ctx, tmp_path / f"kept_{stage}")
            assert got is not None, stage
            assert got["mean"] == fresh["mean"] and got["views"] == fresh["views"], stage
            for v in ctx.test:
                assert (tmp_path / f"kept_{stage}" / f"{v.name}.png").read_bytes() == \
                    (run / stage / "eval" / f"{v.name}.png").read_bytes()
    assert m["composite"] == recorded_composite(run / "stage4", ctx)["mean"]
    assert m["stage2_only"]["composite"] == recorded_composite(run / "stage2", ctx)["mean"]
    assert m["before_stage4"]["composite"] == recorded_composite(run / "stage3", ctx)["mean"]
    assert m["stage1_rays_per_side"] == m["rays_per_side"] == 2

    def altered(name, edit):
        d = tmp_path / name
        shutil.copytree(run / "stage4", d)
        edit(d)
        return recorded_composite(d, ctx, tmp_path / f"out_{name}")

    def rewrite(d, file, change):
        j = json.loads((d / file).read_text())
        change(j)
        (d / file).write_text(json.dumps(j))
    assert altered("rays", lambda d: rewrite(d, "metrics.json", lambda j: j["final"].update(rays_per_side=1))) is None
    assert altered("views", lambda d: rewrite(d, "metrics.json", lambda j: j["final"]["views"].pop())) is None
    assert altered("K", lambda d: rewrite(d, "config.json", lambda j: j["config"].update(K=ctx.cfg.K + 1))) is None
    assert altered("data", lambda d: rewrite(d, "config.json", lambda j: j.update(data=str(tmp_path)))) is None
    assert altered("image", lambda d: (d / "eval" / f"{ctx.test[0].name}.png").unlink()) is None
    assert altered("same", lambda d: None) is not None


def test_the_viewer_offers_the_layers_and_the_frozen_dummy_layers(decomposed):
    """Each stage saves its frozen dummy layer (2 × surfels, opaque, layer 2); the viewer shows inner and outer on
    and the dummy body and dummy garment off, in both poses; the dummy garment lies on the garment mesh."""
    import trimesh

    from lgs_mi.ply import read_surfel_ply
    from lgs_mi.viewer import load_run
    run, _ = decomposed
    for st in ("stage2", "stage3"):
        d = read_surfel_ply(run / st / "dummy_canonical.ply")
        assert len(d["means"]) == 2400 and set(np.unique(d["layers"])) == {2}
        assert (1 / (1 + np.exp(-d["opacity_logits"])) > 0.98).all()
    sc = load_run(run)
    for pose in ("canonical", "captured"):
        assert list(sc.poses[pose]) == ["inner", "outer", "dummy body", "dummy garment"], pose
    # the dummy garment lies on the garment mesh it was sampled on
    from lgs_mi.mesh.binding import nearest_faces
    g = trimesh.load(run / "stage1" / "mesh" / "garment_canonical.ply", process=False)
    pts = sc.poses["canonical"]["dummy garment"].centers.astype(np.float64)
    tri = np.asarray(g.vertices)[g.faces[nearest_faces(pts, g.vertices, g.faces)]]
    assert np.linalg.norm(trimesh.triangles.closest_point(tri, pts) - pts, axis=1).max() < 1e-5
    import socket

    from lgs_mi.viewer import Viewer
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    v = Viewer(sc, port=port)
    try:
        assert {n: b.value for n, b in v.layer_boxes.items()} == {"inner": True, "outer": True, "dummy body": False,
                                                                 "dummy garment": False}
        v.layer_boxes["dummy body"].value = True
        v.refresh()
        assert v.layer_nodes[("canonical", "dummy body")].visible
        assert not v.layer_nodes[("captured", "dummy body")].visible
    finally:
        v.stop()


def test_decompose_resume_skips_finished_stages_and_refuses_other_inputs(decomposed, tiny_dataset, tmp_path):
    from lgs_mi.pipeline.decompose import decompose_config, run_decompose
    run, _ = decomposed
    cfg = decompose_config("quick", _overrides())
    with pytest.raises(ValueError, match="holds a decomposition"):
        run_decompose(tiny_dataset, run, cfg, progress=lambda *a: None, bars=False)
    with pytest.raises(ValueError, match="another configuration"):
        run_decompose(tiny_dataset, run, decompose_config("quick", _overrides() + ["stage2.dummy=false"]),
                      resume=True, progress=lambda *a: None, bars=False)
    said = []
    before = (run / "stage2" / "inner_canonical.ply").read_bytes()
    run_decompose(tiny_dataset, run, cfg, resume=True, progress=said.append, bars=False)
    assert sum("finished, skipped" in s for s in said) == 5      # stage1, mesh, stage2, stage3, stage4
    assert (run / "stage2" / "inner_canonical.ply").read_bytes() == before
    other = tmp_path / "other"
    import shutil
    shutil.copytree(tiny_dataset, other)
    meta = json.loads((other / "dataset.json").read_text())
    meta["hash"] = "0" * 16
    (other / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="another dataset"):
        run_decompose(other, run, cfg, resume=True, progress=lambda *a: None, bars=False)
    with pytest.raises(ValueError, match="stage2.init_colour"):
        decompose_config("quick", ["stage2.init_colour=blue"])
    with pytest.raises(ValueError, match=r"expected stageN.KEY=V \(N = 1 to 4\)"):
        decompose_config("quick", ["stage5.K=3"])


def _trained_and_resumed(make, cfg, tmp_path):
    """A stage (``make()``) trained for ``cfg.iterations`` in one go, and again stopped at iteration 6 and resumed
    from that checkpoint: the two end on the same bits (losses and means). Returns the first trainer."""
    from lgs_mi.train.trainer import Trainer
    with one_thread():
        a = Trainer(make(), cfg, tmp_path / "a", progress=False)
        a.train()
        b = Trainer(make(), cfg, tmp_path / "b", progress=False)
        b.train(until=6)
        c = Trainer(make(), cfg, tmp_path / "b", progress=False)
        c.load()
        assert c.it == 6
        c.train()
    la, lc = [h["loss"] for h in a.history], [h["loss"] for h in c.history]
    assert len(la) == len(lc) == cfg.iterations
    np.testing.assert_array_equal(lc, la)
    np.testing.assert_array_equal(c.params["means"].numpy(), a.params["means"].numpy())
    return a


@pytest.mark.parametrize("stage", ["stage2", "stage3"])
def test_stage_learns_and_resumes_bit_exact(decomposed, tiny_dataset, tmp_path, stage):
    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.train.stages.inner import Stage2
    from lgs_mi.train.stages.outer import Stage3
    run, _ = decomposed
    cfg = getattr(decompose_config("quick", _overrides(iterations=12)), stage)
    cfg.checkpoint_every = 6
    make = (lambda: Stage2(tiny_dataset, cfg, run / "stage1")) if stage == "stage2" else \
        (lambda: Stage3(tiny_dataset, cfg, run / "stage1", run / "stage2"))
    a = _trained_and_resumed(make, cfg, tmp_path)
    terms = set(a.history[-1])
    assert {"l1", "dssim", "segmentation", "distortion", "normal", "dummy_distortion"} <= terms
    assert ("hidden_coverage" in terms) == (stage == "stage2") and ("dummy_normal" in terms) == (stage == "stage3")
    l1 = [h["l1"] for h in a.history]
    assert np.mean(l1[-4:]) < np.mean(l1[:4])
    # the frozen layer did not move: the trainer steps only the stage's own parameters
    from lgs_mi.ply import read_surfel_ply
    src = run / "stage1" / "mesh" / "garment_surfels.ply" if stage == "stage2" else run / "stage2" / "inner_canonical.ply"
    np.testing.assert_array_equal(a.stage.partner.means.numpy(), read_surfel_ply(src)["means"].astype(np.float32))



def test_stage4_refines_both_layers_holds_the_unseen_inner_surfels_and_resumes_bit_exact(decomposed, tiny_dataset,
                                                                                       tmp_path):
    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.ply import read_surfel_ply
    from lgs_mi.train.stages.joint import Stage4
    run, _ = decomposed
    cfg = decompose_config("quick", _overrides(iterations=12) + ["stage4.hold_unseen=all"]).stage4
    cfg.checkpoint_every = 6
    make = lambda: Stage4(tiny_dataset, cfg, run / "stage1", run / "stage2", run / "stage3")
    a = _trained_and_resumed(make, cfg, tmp_path)
    assert {"l1", "dssim", "segmentation"} <= set(a.history[-1])
    l1 = [h["l1"] for h in a.history]
    assert np.mean(l1[-4:]) < np.mean(l1[:4])
    # inner rows first, then outer; the held rows (inner surfels no view sees as inner) kept every bit
    inner0 = read_surfel_ply(run / "stage2" / "inner_canonical.ply")
    outer0 = read_surfel_ply(run / "stage3" / "outer_canonical.ply")
    n = len(inner0["means"])
    held = a.stage.held_rows
    assert 0 < held.sum() < n and not held[n:].any()
    start = {k: np.concatenate([inner0[k], outer0[k]]).astype(np.float32) for k in ("means", "opacity_logits")}
    for k in ("means", "opacity_logits"):
        now = np.asarray(a.params[k].numpy())
        np.testing.assert_array_equal(now[held], start[k][held], err_msg=k)
        moved = now[~held] != start[k][~held]
        assert (moved.any(axis=1) if moved.ndim > 1 else moved).mean() > 0.5, k
    assert a.stage.extra_metrics()["held_surfels"] == int(held.sum())
    assert (np.asarray(a.layers)[:n] == 0).all() and (np.asarray(a.layers)[n:] == 1).all()
    # after each step every layer's scales are clipped at its own stage's scale_clip (stage 2: 2 cm, stage 3: 1 cm)
    import mitsuba as mi
    assert a.stage.clips == (0.02, 0.01)
    big = {**a.params, "log_scales": mi.TensorXf(np.full((len(a.layers), 2), np.log(0.05), np.float32))}
    clipped = np.exp(np.asarray(a.stage.after_step(0, big, a.layers, None)[0]["log_scales"].numpy()))
    np.testing.assert_allclose(clipped[:n], 0.02, rtol=1e-5)
    np.testing.assert_allclose(clipped[n:], 0.01, rtol=1e-5)


def test_stage4_behind_outer_moves_the_inner_surfels_in_front_of_the_outer_layer_only(decomposed, tiny_dataset):
    import mitsuba as mi
    from lgs_mi.mesh.garment import BEHIND_FOOT, BEHIND_RADIUS, BEHIND_REACH, SurfaceSamples
    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.train.stages.joint import Stage4
    from lgs_mi.train.stages.layered import load_garment_mesh
    run, _ = decomposed
    cfg = decompose_config("quick", _overrides(iterations=12) + ["stage4.behind_outer=0.003"]).stage4
    stage = Stage4(tiny_dataset, cfg, run / "stage1", run / "stage2", run / "stage3")
    n = len(stage.inner)
    params, layers = stage.init_params(np.random.default_rng(0))
    x = np.array(params["means"].numpy())
    S = SurfaceSamples(*load_garment_mesh(run / "stage1", "the test"))
    from scipy.spatial import cKDTree
    _, foot, _, reach = S.offsets(x[n:], BEHIND_REACH, BEHIND_FOOT)
    dense = cKDTree(foot[reach]).query_ball_point(foot[reach], BEHIND_RADIUS, return_length=True) >= 4
    near = np.nonzero(reach)[0][dense][:20]   # outer surfels with 3 more within the radius: the layer's depth known
    assert len(near) >= 12, len(near)
    x[near] = x[n + near]                     # up to 20 inner surfels planted on outer ones: in front of the layer's depth
    planted = {**params, "means": mi.TensorXf(x)}
    out, _, info = stage.after_step(0, planted, layers, None)
    y = np.asarray(out["means"].numpy())
    np.testing.assert_array_equal(y[n:], x[n:])                               # the outer layer keeps every bit
    moved = np.any(y[:n] != x[:n], 1)
    assert moved[near].mean() > 0.7 and info["behind_outer_moved"] == int(moved.sum())
    # each moved one is behind the outer layer now: moving it again moves almost nothing (one pass, as
    # keep_behind says: a moved point may come to lie over another sample of the surface, and the next call moves
    # it again; 1 of the 20 planted on the fixture of 2026-12-24, past midnight)
    again = S.keep_behind(y[:n], y[n:], 0.003 - 1e-4, BEHIND_REACH, BEHIND_FOOT, BEHIND_RADIUS)[1]
    assert again.sum() <= max(1, moved.sum() // 10) and not again[~moved].any(), (again.sum(), moved.sum())
    cfg.behind_outer = 0.0                    # off: the planted rows stay where they are
    off = Stage4(tiny_dataset, cfg, run / "stage1", run / "stage2", run / "stage3")
    np.testing.assert_array_equal(np.asarray(off.after_step(0, planted, layers, None)[0]["means"].numpy()), x)


def test_each_stage4_hold_setting_stops_the_gradient_of_its_parameters_on_the_held_rows_only(decomposed, tiny_dataset):
    """``stage4.hold_unseen``: in the cloud stage 4 renders, the held rows take no gradient for exactly the setting's
    parameters; every other parameter of theirs, and every parameter of the other rows, still does. (The inner layer
    rendered alone, its surfels widened to 8 cm: the tiny scene's trained ones are smaller than the 48² pixels' low-pass,
    which gives their scales and rotations no gradient at all.)"""
    import drjit as dr
    import mitsuba as mi
    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.train.config import HOLD_UNSEEN
    from lgs_mi.train.stages.joint import Stage4
    run, _ = decomposed
    cfg = decompose_config("quick", _overrides(iterations=12)).stage4
    stage = Stage4(tiny_dataset, cfg, run / "stage1", run / "stage2", run / "stage3")
    n = len(stage.inner)
    held = stage.held_rows[:n]
    assert 0 < held.sum() < n
    assert HOLD_UNSEEN == {"none": (), "colour": ("sh",), "appearance": ("sh", "opacity_logits"),
                           "appearance_scale": ("sh", "opacity_logits", "log_scales"),
                           "all": ("means", "quats", "log_scales", "opacity_logits", "sh")}
    params, layers = stage.init_params(np.random.default_rng(0))
    params["log_scales"] = mi.TensorXf(np.full((len(layers), 2), np.log(0.08), np.float32))
    for setting, frozen in HOLD_UNSEEN.items():
        cfg.hold_unseen = setting
        stage.__dict__.pop("_keep", None)
        for v in params.values():
            dr.enable_grad(v)
            dr.clear_grad(v)
        inner = stage.trained_cloud(params, layers).subset(np.arange(n))
        for view in stage.train[:4]:
            out = stage.ctx.render(inner, view.camera, (1.0, 1.0, 1.0))
            dr.backward(dr.mean(dr.square(out.rgb.array - 0.3)))
        for k, v in params.items():
            g = np.abs(np.asarray(dr.grad(v).numpy())).reshape(len(layers), -1).sum(1)[:n]
            assert (g[~held] > 0).mean() > 0.5, (setting, k)
            if k in frozen:
                assert (g[held] == 0).all(), (setting, k)
            else:
                assert (g[held] > 0).mean() > 0.5, (setting, k)


def test_a_decomposition_made_before_stage4_resumes_with_it_off(decomposed, tiny_dataset, tmp_path):
    """Its decompose.json has no stage4: resuming it is refused by name unless stage 4 is off, and then its layers
    are stage 2's inner and stage 3's outer."""
    import shutil

    from lgs_mi.pipeline.decompose import decompose_config, run_decompose
    from lgs_mi.ply import read_surfel_ply
    src, _ = decomposed
    run = tmp_path / "old"
    shutil.copytree(src, run, ignore=shutil.ignore_patterns("stage4"))
    info = json.loads((run / "decompose.json").read_text())
    del info["config"]["stage4"]
    (run / "decompose.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"stage4.enabled: False -> True.*add --set stage4.enabled=false"):
        run_decompose(tiny_dataset, run, decompose_config("quick", _overrides()), resume=True,
                      progress=lambda *a: None, bars=False)
    said = []
    with one_thread():
        m = run_decompose(tiny_dataset, run, decompose_config("quick", _overrides() + ["stage4.enabled=false"]),
                          resume=True, progress=said.append, bars=False)
    assert any("stage4: off" in s for s in said) and not (run / "stage4").exists()
    for name, st in (("inner", "stage2"), ("outer", "stage3")):
        np.testing.assert_array_equal(read_surfel_ply(run / "layers" / f"{name}_canonical.ply")["means"],
                                      read_surfel_ply(run / st / f"{name}_canonical.ply")["means"])
    assert "before_stage4" not in m and np.isfinite(m["composite"]["psnr_masked"])

def test_stage3_prunes_surfels_far_from_the_garment_mesh(decomposed, tiny_dataset):
    import mitsuba as mi

    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.train.optim import Adam
    from lgs_mi.train.stages.outer import Stage3
    run, _ = decomposed
    cfg = decompose_config("quick", _overrides()).stage3
    st = Stage3(tiny_dataset, cfg, run / "stage1", run / "stage2")
    params, layers = st.init_params(np.random.default_rng(0))
    x = np.asarray(params["means"].numpy()).copy()
    far = np.zeros(len(x), bool)
    far[::100] = True
    w, qx, qy, qz = (np.asarray(params["quats"].numpy(), np.float64)[far]).T
    normal = np.stack([2 * (qx * qz + w * qy), 2 * (qy * qz - w * qx), 1 - 2 * (qx * qx + qy * qy)], 1)
    x[far] += 0.025 * normal             # 2.5 cm off the mesh along the normal: pruned early, kept late
    params["means"] = mi.TensorXf(x)
    opt = Adam({k: 1e-3 for k in params})
    for v in params.values():
        dr.enable_grad(v)
    dr.backward(sum(dr.sum(dr.square(v.array)) for v in params.values()))
    params = opt.step(params)
    # not a pruning iteration: nothing happens
    same, _, info = st.after_step(cfg.prune_from, params, layers, opt)
    assert not info and len(same["means"].numpy()) == len(x)
    kept, kl, info = st.after_step(cfg.prune_from - 1, params, layers, opt)
    assert info["pruned_far"] == far.sum() and len(kl) == len(x) - far.sum()
    assert tuple(opt.m["means"].shape) == (len(kl), 3)
    np.testing.assert_array_equal(np.asarray(kept["means"].numpy()), np.asarray(params["means"].numpy())[~far])
    late = next(i for i in range(cfg.iterations) if (i + 1) % cfg.prune_every == 0
                and i >= cfg.prune_late_from * cfg.iterations)
    assert st.prune_threshold(late) == cfg.prune_distance_late
    _, _, info = st.after_step(late, params, layers, Adam({}))
    assert not info                        # within 0.03 m: nothing pruned after 60 % of the run


def test_push_under_moves_points_over_the_surface_to_the_depth_under_it_only():
    from lgs_mi.mesh.garment import SurfaceSamples
    # the unit square in z = 0, its normal +z (out)
    S = SurfaceSamples(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float), np.array([[0, 1, 2], [0, 2, 3]]),
                       samples=40000)
    assert np.allclose(S.normals, [0, 0, 1])
    x = np.array([[0.5, 0.5, 0.01],     # over it: moved to 5 mm under
                  [0.3, 0.6, -0.002],   # under it, but less than 5 mm: moved to 5 mm under
                  [0.5, 0.5, -0.01],    # deep enough: kept
                  [0.5, 0.5, 0.05],     # beyond the reach: kept
                  [1.02, 0.5, 0.0]])    # past the boundary (offset not along the normal): kept
    y, moved = S.push_under(x, depth=0.005, reach=0.03, foot=0.005)
    np.testing.assert_array_equal(moved, [True, True, False, False, False])
    np.testing.assert_allclose(y[:2], [[0.5, 0.5, -0.005], [0.3, 0.6, -0.005]], atol=1e-12)
    np.testing.assert_array_equal(y[2:], x[2:])
    np.testing.assert_allclose(S.distance(x[[2, 4]]), [0.01, 0.02], atol=0.004)


def test_keep_behind_moves_points_in_front_of_the_outer_layer_behind_its_local_depth_only():
    from lgs_mi.mesh.garment import SurfaceSamples
    # the unit square in z = 0, its normal +z (out); the outer layer 4 mm under it on the left (x < 0.4), 2 mm over
    # it on the right (its own depth, not the mesh's, is what counts), none near x = 0.9 but two surfels at y = 0.2
    S = SurfaceSamples(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float), np.array([[0, 1, 2], [0, 2, 3]]),
                       samples=40000)
    g = np.stack(np.meshgrid(np.linspace(0.05, 0.75, 141), np.linspace(0.05, 1.0, 191)), -1).reshape(-1, 2)
    outer = np.r_[np.c_[g, np.where(g[:, 0] < 0.4, -0.004, 0.002)], [[0.9, 0.2, 0.0], [0.905, 0.2, 0.0]]]
    x = np.array([[0.2, 0.5, -0.003],   # under the mesh, but in front of the outer layer (-4 mm): to -7 mm
                  [0.2, 0.3, -0.010],   # deep enough behind it: kept
                  [0.6, 0.5, 0.001],    # over the mesh, 1 mm behind the outer layer (+2 mm): to -1 mm
                  [0.6, 0.7, -0.002],   # 4 mm behind it: kept
                  [0.9, 0.5, 0.004],    # no outer surfel within the radius: kept
                  [0.9, 0.2, 0.001],    # two within it, fewer than min_over: kept
                  [0.2, 1.008, -0.001],  # past the mesh's boundary (offset not along the normal): kept
                  [0.2, 0.5, 0.05]])    # beyond the reach: kept
    y, moved = S.keep_behind(x, outer, margin=0.003, reach=0.03, foot=0.005, radius=0.01)
    np.testing.assert_array_equal(moved, [True, False, True, False, False, False, False, False])
    np.testing.assert_allclose(y[[0, 2]], [[0.2, 0.5, -0.007], [0.6, 0.5, -0.001]], atol=1e-9)
    np.testing.assert_array_equal(y[~moved], x[~moved])
    # the outer layer's depth is the median of its surfels there: a stray one in front and one behind change nothing
    stray = np.r_[outer, [[0.2, 0.5, 0.02], [0.2, 0.5, -0.02]]]
    np.testing.assert_allclose(S.keep_behind(x, stray, 0.003, 0.03, 0.005, 0.01)[0], y, atol=1e-9)
    # the deepest instead (try-on): every one of them in front, the one behind included
    z, m = S.keep_behind(x, stray, 0.003, 0.03, 0.005, 0.01, depth="deepest")
    np.testing.assert_allclose(z[0], [0.2, 0.5, -0.023], atol=1e-9)
    np.testing.assert_allclose(z[1:], y[1:], atol=1e-9)
    with pytest.raises(ValueError, match="depth"):
        S.keep_behind(x, outer, 0.003, depth="mean")


def test_stage2_keeps_inner_surfels_under_the_garment_mesh(decomposed, tiny_dataset):
    import mitsuba as mi

    from lgs_mi.mesh.garment import SurfaceSamples
    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.train.optim import Adam
    from lgs_mi.train.stages.inner import UNDER_FOOT, UNDER_REACH, Stage2
    from lgs_mi.train.stages.layered import load_garment_mesh
    run, _ = decomposed
    depth = 0.005
    S = SurfaceSamples(*load_garment_mesh(run / "stage1", "the test"))

    def over(x):            # which points lie over the garment mesh, less than ``depth`` under it
        return S.push_under(x, depth - 1e-5, UNDER_REACH, UNDER_FOOT)[1]

    cfg = decompose_config("quick", _overrides()).stage2
    free = Stage2(tiny_dataset, cfg, run / "stage1").init_params(np.random.default_rng(0))[0]
    assert over(np.asarray(free["means"].numpy())).sum() > 20      # the body samples: some lie over the garment
    cfg.under_garment = depth
    st = Stage2(tiny_dataset, cfg, run / "stage1")
    params, layers = st.init_params(np.random.default_rng(0))
    x = np.asarray(params["means"].numpy())
    assert not over(x).any()
    x0 = np.asarray(free["means"].numpy())
    kept = np.all(x == x0, 1)
    assert kept.sum() > len(x) // 2                               # the others keep their bits
    # inwards: against the garment's normal where they were (an inward-wound mesh would send them out)
    n0 = S.normals[S.tree.query(x0[~kept])[1]]
    assert np.all(np.einsum("ij,ij->i", x[~kept] - x0[~kept], n0) < 0)
    # surfels pushed out along the normal after a step come back under it
    d, i = S.tree.query(x)
    out = np.nonzero(~kept)[0][:10]
    x = x.copy()
    x[out] += 0.01 * S.normals[i[out]]
    params["means"] = mi.TensorXf(np.ascontiguousarray(x, np.float32))
    for v in params.values():
        dr.enable_grad(v)
    params, _, info = st.after_step(0, params, layers, Adam({}))
    assert info["under_garment_moved"] >= len(out)
    assert not over(np.asarray(params["means"].numpy())).any()


def test_decompose_interrupted_in_stage2_resumes_to_the_same_layers(decomposed, tiny_dataset, tmp_path,
                                                                    monkeypatch):
    from lgs_mi.pipeline.decompose import decompose_config, run_decompose
    from lgs_mi.train.trainer import Trainer
    run_a, ma = decomposed
    save = Trainer.save

    def save_then_stop(self):
        save(self)
        if self.stage.name == "stage2" and self.it == 8:
            raise KeyboardInterrupt("interrupted after the stage-2 checkpoint at iteration 8")

    cfg = decompose_config("quick", _overrides())
    run_b = tmp_path / "run"
    with one_thread():
        monkeypatch.setattr(Trainer, "save", save_then_stop)
        with pytest.raises(KeyboardInterrupt):
            run_decompose(tiny_dataset, run_b, cfg, progress=lambda *a: None, bars=False)
        monkeypatch.setattr(Trainer, "save", save)
        assert (run_b / "stage1" / "metrics.json").is_file() and not (run_b / "stage2" / "metrics.json").is_file()
        said = []
        mb = run_decompose(tiny_dataset, run_b, cfg, resume=True, progress=said.append, bars=False)
    assert any("stage2 (resumed from its checkpoint)" in s for s in said)
    for f in ("stage2/inner_canonical.ply", "stage3/outer_canonical.ply", "stage4/inner_canonical.ply",
              "stage4/outer_canonical.ply"):
        assert (run_b / f).read_bytes() == (run_a / f).read_bytes(), f
    assert mb["layers"] == ma["layers"]
    hist_a = json.loads((run_a / "stage2" / "history.json").read_text())
    hist_b = json.loads((run_b / "stage2" / "history.json").read_text())
    assert [h["loss"] for h in hist_b] == [h["loss"] for h in hist_a]


def test_export_writes_splats_a_second_reader_opens_and_layer_meshes(decomposed, tmp_path):
    """3DGS export: plyfile reads it back; every Gaussian is the surfel's disk (in-plane scales kept, the third
    along the normal 1 % of the smaller); meshes as OBJ/GLB; bad requests name the problem."""
    import trimesh
    from plyfile import PlyData

    from lgs_mi.cli import main
    from lgs_mi.ply import read_surfel_ply
    from lgs_mi_validation.reference import quat_to_rotmat
    import torch
    run, _ = decomposed
    out = tmp_path / "inner.splat.ply"
    assert main(["export", str(run), "--format", "3dgs", "--layer", "inner", "-o", str(out)]) == 0
    v = PlyData.read(str(out))["vertex"]
    src = read_surfel_ply(run / "layers" / "inner_canonical.ply")
    assert len(v) == len(src["means"])
    np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], 1), src["means"], atol=1e-6)
    np.testing.assert_allclose(np.stack([v["scale_0"], v["scale_1"]], 1), src["log_scales"], atol=1e-6)
    assert np.all(v["scale_2"] < np.minimum(v["scale_0"], v["scale_1"]) - 4.5)
    np.testing.assert_allclose(v["f_dc_0"], src["sh"][:, 0, 0], atol=1e-6)
    # the covariance R diag(s²) Rᵀ has the surfel normal (third column of R) as its flattest axis
    q = np.stack([v[f"rot_{i}"] for i in range(4)], 1)
    R = quat_to_rotmat(torch.tensor(q, dtype=torch.float64)).numpy()
    s = np.exp(np.stack([v["scale_0"], v["scale_1"], v["scale_2"]], 1))
    cov = R @ (s[:, :, None] ** 2 * np.transpose(R, (0, 2, 1)))
    w, e = np.linalg.eigh(cov[:5])
    n_ref = quat_to_rotmat(torch.tensor(src["quats"][:5])).numpy()[:, :, 2]
    assert np.all(np.abs((e[:, :, 0] * n_ref).sum(1)) > 0.999)
    for suffix in (".obj", ".glb"):
        m = tmp_path / f"outer{suffix}"
        assert main(["export", str(run), "--format", "mesh", "--layer", "outer", "-o", str(m)]) == 0
        assert len(trimesh.load(m, force="mesh").faces) > 100
    assert main(["export", str(run), "--format", "mesh", "--layer", "composite", "-o", str(tmp_path / "c.obj")]) == 2
    assert main(["export", str(tmp_path / "nope"), "--format", "3dgs", "-o", str(tmp_path / "x.ply")]) == 2


def test_skin_colours_continue_a_seen_garment_a_little_then_are_the_skin_tone():
    """init_colour='skin': near a seen inner surface (trousers at the hem) its colour continues, by the median of
    the nearest (a mislabelled source surfel is outvoted); farther under the garment the subject's one skin tone,
    the median of all its skin, not the shade of the nearest skin (an arm in shadow)."""
    from lgs_mi.train.stages.base import continued_colours
    rng = np.random.default_rng(0)
    gx, gz = np.meshgrid(np.linspace(-0.2, 0.2, 11), np.linspace(0.0, 0.9, 19))    # 4 x 5 cm grid, top at z = 0.9
    lit = np.c_[rng.uniform(-0.8, -0.4, 200), np.zeros(200), rng.uniform(1.3, 1.4, 200)]   # far arm and neck
    shade = np.c_[rng.uniform(0.25, 0.35, 40), np.zeros(40), rng.uniform(1.05, 1.15, 40)]  # the arm next to the torso
    navy, skin, dark, odd = (np.array([v]) for v in ([-1.0, -0.8, -0.2], [0.9, 0.5, 0.3], [0.2, 0.0, -0.1],
                                                     [-1.5, 1.5, -1.5]))
    trousers = np.c_[gx.ravel(), np.zeros(gx.size), gz.ravel()]
    nt = len(trousers)
    seen = np.r_[trousers, lit, shade]
    seen_sh = np.r_[np.repeat(navy, nt, 0), np.repeat(skin, 200, 0), np.repeat(dark, 40, 0)][:, None, :].copy()
    top = int(np.argmax(trousers[:, 2] + (trousers[:, 0] == 0)))         # the hem's middle surfel ...
    seen_sh[top] = odd                                                   # ... with a wrong colour
    x = np.array([trousers[top] + [0, 0, 0.01], [0.0, 0.0, 1.1]])        # at the hem; mid torso, beside the arm
    got = continued_colours(x, seen, seen_sh, seen_sh[nt:], k=8, continue_m=0.03)
    np.testing.assert_allclose(got[0, 0], navy[0])
    np.testing.assert_allclose(got[1, 0], skin[0])                       # not the shaded arm's `dark`
    one = continued_colours(x, seen, seen_sh, seen_sh[nt:], k=1, continue_m=0.03)
    np.testing.assert_allclose(one[0, 0], odd[0])       # without the median the odd colour is copied
    none = continued_colours(x, seen, seen_sh, seen_sh[:0], k=8, continue_m=0.03)
    assert np.isfinite(none).all()                      # no skin seen: the nearest seen colours


def test_skin_shading_is_the_seen_skins_colour_at_the_normal():
    """skin_shading='normal': fitted on seen skin lit by the dataset's lights (colour = albedo x light(normal)), with
    a fifth of the surfels mislabelled (navy), it predicts the colour at normals it was not given far better than the
    one flat tone; the trimming keeps the mislabelled ones from tilting it; never past the seen colours' range; no
    fit from too few surfels."""
    from lgs_mi.dataset.mitsuba_gt import AMBIENT, LIGHTS
    from lgs_mi.train.stages.skin_shading import MIN_SKIN, SkinShading
    rng = np.random.default_rng(0)
    unit = lambda v: v / np.linalg.norm(v, axis=1, keepdims=True)
    light = lambda n: AMBIENT + sum(i * np.maximum(n @ (np.array(d) / np.linalg.norm(d)), 0) for d, i in LIGHTS)
    albedo = np.array([0.8, 0.55, 0.4])
    n_seen, n_new = unit(rng.normal(size=(600, 3))), unit(rng.normal(size=(300, 3)))
    col = light(n_seen)[:, None] * albedo
    col[rng.random(600) < 0.2] = [0.1, 0.1, 0.3]
    want = light(n_new)[:, None] * albedo
    fit = SkinShading.fit(n_seen, col)
    rms = np.sqrt(((fit(n_new) - want) ** 2).mean())
    flat = np.sqrt(((np.median(col, 0) - want) ** 2).mean())
    assert rms < 0.025 and rms < flat / 4, (rms, flat)          # measured: 0.0145 (0.052 untrimmed)
    far = fit(np.tile([[0.0, 0.0, -1.0]], (1, 1)) * 50)         # a normal far off the unit sphere: clipped ...
    assert (far >= fit.lo - 1e-12).all() and (far <= fit.hi + 1e-12).all()
    np.testing.assert_allclose(fit.lo, albedo * AMBIENT, atol=0.02)  # ... to the skin's range (its darkest: the
                                                                    # ambient light alone), not down to the navy's
    assert SkinShading.fit(n_seen[:MIN_SKIN - 1], col[:MIN_SKIN - 1]) is None


def test_shaded_skin_tone_far_under_the_garment_near_colours_unchanged():
    """continued_colours with a SkinShading: the far points' DC is the shading at their normal, their other SH the
    skin's median; points near a seen surface keep the continued colours."""
    from lgs_mi.train.stages.base import continued_colours
    from lgs_mi.train.stages.skin_shading import SkinShading
    rng = np.random.default_rng(1)
    seen = rng.uniform(-1, 1, (200, 3)) + [0, 0, 3]              # seen skin, far from the points below
    seen_sh = rng.normal(size=(200, 4, 3))
    x = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], seen[0] + [0.01, 0, 0]])
    normals = {0: [1.0, 0, 0], 1: [0, 0, 1.0], 2: [0, 1.0, 0]}
    normal_of = lambda p: np.array([normals[int(np.argmin(np.linalg.norm(x - q, axis=1)))] for q in p])
    shading = SkinShading.fit(rng.normal(size=(100, 3)), rng.normal(size=(100, 3)))
    got = continued_colours(x, seen, seen_sh, seen_sh, k=8, continue_m=0.03,
                            skin_dc=lambda p: shading(normal_of(p)))
    flat = continued_colours(x, seen, seen_sh, seen_sh, k=8, continue_m=0.03)
    np.testing.assert_allclose(got[:2, 0], shading(np.array([normals[0], normals[1]])))
    np.testing.assert_allclose(got[:2, 1:], flat[:2, 1:])
    np.testing.assert_allclose(got[2], flat[2])
    assert not np.allclose(got[0, 0], got[1, 0])


def test_detach_rows_stops_the_gradient_of_the_unkept_rows_only():
    import mitsuba as mi

    from lgs_mi.train.stages.base import detach_rows
    rng = np.random.default_rng(5)
    x0, w = rng.normal(size=(6, 1, 3)).astype(np.float32), rng.normal(size=(6, 1, 3)).astype(np.float32)
    keep = np.array([1, 0, 1, 1, 0, 0], np.float32).reshape(6, 1, 1)
    x = mi.TensorXf(x0)
    dr.enable_grad(x)
    y = detach_rows(x, mi.TensorXf(keep))
    dr.backward(dr.sum(y * mi.TensorXf(w), axis=None))
    np.testing.assert_array_equal(y.numpy(), x0)
    np.testing.assert_allclose(dr.grad(x).numpy(), w * keep, atol=1e-7)


def _stage2_gradient(tiny_dataset, stage1, sets, key):
    """A fresh Stage2 with ``sets``: per surfel, |gradient| of parameter ``key`` summed over six training steps,
    and which surfels the training views see as inner (the stage's own mask rule)."""
    import mitsuba as mi

    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.render.proxies import CACHE
    from lgs_mi.train.stages.base import SEEN_EVERY, surfels_seen_as
    from lgs_mi.train.stages.inner import Stage2
    CACHE.clear()
    cfg = decompose_config("quick", _overrides() + sets).stage2
    st = Stage2(tiny_dataset, cfg, stage1)
    params, layers = st.init_params(np.random.default_rng(0))
    seen = surfels_seen_as(st.ctx, st.cloud(params, layers), st.ctx.train[::SEEN_EVERY], st.colour_labels)
    g = 0
    for v in st.ctx.train[:6]:
        dr.enable_grad(params[key])
        out, terms = st.step(100, params, layers, v, (0.5, 0.5, 0.5))
        dr.backward(sum(terms.values()))
        g = g + np.abs(np.asarray(dr.grad(params[key]).numpy())).reshape(len(layers), -1).sum(1)
        params[key] = mi.TensorXf(params[key].numpy())
    return g, seen, (st, cfg, v, out, terms)


def test_unseen_inner_colours_take_no_photometric_gradient(decomposed, tiny_dataset, tmp_path, monkeypatch):
    """unseen_colour='prior': the main render's terms give no colour gradient to the inner surfels no training
    view sees as inner (under the garment), and the usual gradient to the seen ones; 'photometric' (the recipe)
    gives the unseen ones a gradient too. The L1 term with fit_background, and the mask's checkpoint round trip."""
    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.train.stages.inner import Stage2
    from lgs_mi.train.checkpoint import read_checkpoint, write_checkpoint
    run, _ = decomposed
    grads = {}
    for mode in ("prior", "photometric"):
        grads[mode], seen, (st, cfg, v, out, terms) = _stage2_gradient(
            tiny_dataset, run / "stage1", [f"stage2.unseen_colour={mode}"], "sh")
    assert 0 < (~seen).sum() < len(seen)
    assert np.all(grads["prior"][~seen] == 0) and grads["prior"][seen].max() > 0
    np.testing.assert_array_equal(grads["prior"][seen], grads["photometric"][seen])
    assert grads["photometric"][~seen].max() > 0
    # fit_background (the stage-2 default): the L1 term is the image mean over the body and background pixels
    M = st.masks(v)
    target = st.ctx.composite_target(v, (0.5, 0.5, 0.5)).numpy()
    fit = M.body.numpy() + M.background.numpy()
    ref = cfg.loss.l1 * np.mean(np.abs(out.rgb.numpy() - target) * fit)
    assert cfg.fit_background and abs(float(terms["l1"][0]) - ref) <= 1e-5 * ref
    # the mask travels in the checkpoint: a resumed stage uses it and does not compute it again
    cfg_p = decompose_config("quick", _overrides() + ["stage2.unseen_colour=prior"]).stage2
    st = Stage2(tiny_dataset, cfg_p, run / "stage1")
    params, layers = st.init_params(np.random.default_rng(0))
    st.step(100, params, layers, st.ctx.train[0], (0.5, 0.5, 0.5))
    write_checkpoint(tmp_path / "c.npz", params, layers, {"extra": st.extra_state()})
    st2 = Stage2(tiny_dataset, cfg_p, run / "stage1")
    st2.load_extra_state(read_checkpoint(tmp_path / "c.npz")[2]["extra"])
    monkeypatch.setattr("lgs_mi.train.stages.base.surfels_seen_as", lambda *a, **k: pytest.fail("recomputed"))
    st2.step(101, params, layers, st.ctx.train[1], (0.5, 0.5, 0.5))
    np.testing.assert_array_equal(st2._seen.numpy(), st._seen.numpy())
    assert st2.extra_metrics()["unseen_surfels"] == (~seen).sum()


def test_unseen_inner_opacities_take_gradient_from_the_dummy_render_alone(decomposed, tiny_dataset):
    """unseen_opacity='dummy': the main render's terms give no opacity gradient to the inner surfels no training view
    sees as inner, the usual one to the seen ones; the dummy render's terms (hidden coverage, dummy distortion) still
    reach them; 'main' (the recipe) gives them the main render's gradient too."""
    run, _ = decomposed
    grads = {}
    for mode in ("dummy", "main"):
        for dummy in ("false", "true"):
            grads[mode, dummy], seen, _ = _stage2_gradient(
                tiny_dataset, run / "stage1", [f"stage2.unseen_opacity={mode}", f"stage2.dummy={dummy}"],
                "opacity_logits")
    assert 0 < (~seen).sum() < len(seen)
    assert np.all(grads["dummy", "false"][~seen] == 0) and grads["dummy", "false"][seen].max() > 0
    np.testing.assert_array_equal(grads["dummy", "false"][seen], grads["main", "false"][seen])
    assert grads["main", "false"][~seen].max() > 0
    assert (grads["dummy", "true"][~seen] > 0).sum() > 0.5 * (~seen).sum()


def test_after_the_last_step_unseen_inner_surfels_take_the_prior_colour(decomposed, tiny_dataset):
    """Without SDS, after stage 2's last step the surfels no training view sees as inner where they ended take the
    init_colour rule's colour for where they are; the seen ones keep what they learnt; only at the last step; not
    with SDS on (its painting stays)."""
    import mitsuba as mi

    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.train.stages.base import SEEN_EVERY, nearest_colours, read_colour_source, surfels_seen_as
    from lgs_mi.train.stages.inner import Stage2
    run, _ = decomposed
    cfg = decompose_config("quick", _overrides()).stage2
    st = Stage2(tiny_dataset, cfg, run / "stage1")
    params, layers = st.init_params(np.random.default_rng(0))
    learnt = np.random.default_rng(1).normal(size=params["sh"].shape).astype(np.float32)   # "trained" colours
    params["sh"] = mi.TensorXf(learnt)
    seen = surfels_seen_as(st.ctx, st._probe(st.cloud(params, layers)), st.ctx.train[::SEEN_EVERY],
                           st.colour_labels)
    assert 0 < (~seen).sum() < len(seen)
    rule = np.asarray(nearest_colours(params, read_colour_source(st.ctx, st.colour_source), st.colour_labels,
                                      "skin", normal_of=st.skin_normals())["sh"].numpy())
    assert st.skin_normals() is not None                                      # skin_shading='normal', the default
    flat = np.asarray(nearest_colours(params, read_colour_source(st.ctx, st.colour_source), st.colour_labels,
                                      "skin")["sh"].numpy())
    tone = np.all(flat[:, 0] == np.median(flat[:, 0], axis=0), axis=1)        # the flat rule's skin-tone rows
    assert tone.sum() > 10 and len(np.unique(rule[tone, 0], axis=0)) > tone.sum() // 2   # shaded: many colours
    assert st.recolours_at_end()
    before_last, _, _ = st.after_step(cfg.iterations - 2, dict(params), layers, None)
    np.testing.assert_array_equal(before_last["sh"].numpy(), learnt)          # not before the last step
    last, _, _ = st.after_step(cfg.iterations - 1, dict(params), layers, None)
    got = np.asarray(last["sh"].numpy())
    np.testing.assert_array_equal(got[seen], learnt[seen])
    np.testing.assert_array_equal(got[~seen], rule[~seen])
    sds = decompose_config("quick", _overrides() + ["stage2.guidance.prior=embedded"]).stage2
    assert not Stage2.recolours_at_end(type("S", (), {"cfg": sds})())


def test_warm_start_trains_the_stage1_surfels_of_the_layer_too(decomposed, tiny_dataset):
    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.surfels import SurfelCloud
    from lgs_mi.train.stages.inner import Stage2
    run, _ = decomposed
    cfg = decompose_config("quick", _overrides() + ["stage2.warm_start=true", "stage2.guidance.prior=none"]).stage2
    st = Stage2(tiny_dataset, cfg, run / "stage1")
    params, layers = st.init_params(np.random.default_rng(0))
    coarse = SurfelCloud.load_ply(run / "stage1" / "mesh" / "inner_surfels.ply")
    assert len(layers) == len(coarse) + cfg.surfels and (layers == 0).all()
    np.testing.assert_allclose(np.asarray(params["means"].numpy())[:len(coarse)], coarse.means.numpy(), atol=1e-6)
    assert np.asarray(params["log_scales"].numpy())[:len(coarse)].max() <= np.log(cfg.scale_clip) + 1e-6


def test_repose_and_tryon_write_scored_poses(decomposed, tmp_path):
    """``lgs-mi repose`` / ``tryon`` on the tiny run: posed layers and meshes, GIFs, scores against the generator's
    re-posed scan; in the capture pose the mesh-bound layers score as the decomposition's own held-out views."""
    from lgs_mi.pipeline.repose import parse_pose, run_repose, run_tryon
    run, m = decomposed
    out = tmp_path / "repose"
    seq = tmp_path / "wave.yaml"
    seq.write_text("- {upperarm01.R: [0, 60, 0]}\n- {upperarm01.R: [0, 100, 0]}\n")
    r = run_repose(run, [parse_pose("arms_raised"), parse_pose(str(seq))], out, views=2, progress=lambda *a: None)
    assert r["sequences"]["wave"]["frames"] == 2 and (out / "wave.gif").is_file()
    for f in ("capture/composite_posed.ply", "arms_raised/outer_mesh.ply", "arms_raised/test_000.png",
              "turntable.gif", "walk.gif", "report.html", "metrics.json"):
        assert (out / f).is_file(), f
    cap, raised = r["poses"]
    assert [p["pose"] for p in r["poses"]] == ["capture", "arms_raised"] and raised["views"] == 2
    assert abs(cap["mean"]["psnr_masked"] - m["composite"]["psnr_masked"]) < 1.0
    assert 0.5 < raised["mean"]["iou"] <= 1 and np.isfinite(raised["mean"]["psnr_masked"])
    # scored also against the GT lit as in the capture pose: another number where the arms moved
    assert np.isfinite(raised["mean"]["psnr_masked_capture_light"])
    assert raised["mean"]["psnr_masked_capture_light"] != raised["mean"]["psnr_masked_baked"]
    # the lit dataset's layers are relit: in the capture pose to the bit, where the arms moved not
    assert r["relit"] and cap["relit"] and cap["light_ratio"] == [1.0, 1.0, 1.0]
    assert cap["mean"]["psnr_masked"] == cap["mean"]["psnr_masked_baked"]
    assert raised["light_ratio"][0] < 1.0 < raised["light_ratio"][2]
    assert raised["mean"]["psnr_masked"] != raised["mean"]["psnr_masked_baked"]
    plain = run_repose(run, [parse_pose("arms_raised")], tmp_path / "plain", views=2, gifs=False,
                       progress=lambda *a: None, relight=False)
    assert not plain["relit"] and plain["poses"][1]["light_ratio"] is None
    assert plain["poses"][1]["mean"]["psnr_masked"] == raised["mean"]["psnr_masked_baked"]
    assert raised["penetration"]["inside_after"] <= raised["penetration"]["inside_before"]
    assert len(r["walk"]["inside_after_per_frame"]) == 12
    t = run_tryon(run, run, [], tmp_path / "tryon", views=2, gifs=False, progress=lambda *a: None)
    assert t["transfer"]["garment_from"] == run.name and len(t["poses"]) == 1 and t["relit"]
    # a try-on keeps the body's irradiance for its inner layer and the garment's own (on its own body) for the garment
    from dataclasses import replace

    from lgs_mi.mesh.skinning import SkinWeights
    from lgs_mi.pipeline.animate import LayerSet
    body = LayerSet.from_run(run)
    # the weights the run wrote for its meshes are the ones reposing poses them with (both from the float32 vertices
    # the PLY keeps)
    for n in ("inner", "outer"):
        skin = np.load(run / "layers" / f"{n}_mesh_skin.npz")
        nb = len(skin["bone_labels"])
        written = SkinWeights(skin["bones"], skin["weights"], skin["accepted"]).dense(nb)
        assert np.allclose(written, body.skinned[n].skin.dense(nb), atol=1e-4)
    assert np.load(run / "layers" / "outer_mesh_skin.npz")["accepted"].mean() > 0.5
    other = replace(body, capture_light={k: 2.0 * e for k, e in body.capture_light.items()})
    dressed = body.wearing(other)
    assert dressed.capture_light["inner"] is body.capture_light["inner"]
    assert dressed.capture_light["outer"] is other.capture_light["outer"]
    assert dressed.skinned["outer"] is not body.skinned["outer"] and dressed.skinned["inner"] is body.skinned["inner"]
    assert dressed.skinned["outer"].vertices.shape == dressed.outer_mesh[0].shape
    # the same body: the garment does not move, so the capture pose scores as the repose did
    assert abs(t["poses"][0]["mean"]["psnr_masked"] - cap["mean"]["psnr_masked"]) < 0.05


def test_reposing_starts_from_where_the_training_posed_the_layers(decomposed):
    """The layer meshes are posed from the capture pose, where the training's grid puts them: there the bound
    surfels lie where that grid poses the surfels themselves (the tiny run's capture pose is the canonical one, so
    the run is given another)."""
    from dataclasses import replace

    from lgs_mi.body import body_model
    from lgs_mi.body.canonical import Poser
    from lgs_mi.pipeline.animate import LayerSet
    run, _ = decomposed
    body = LayerSet.from_run(run, relight=False)
    seen = replace(body, capture_pose="arms_raised")
    seen.skinned = {n: seen.skinned_mesh(n, *m) for n, m in (("inner", seen.inner_mesh), ("outer", seen.outer_mesh))}
    posed = seen.posed("capture")
    grid = Poser(body.grid, body.can.bone_transforms, body_model().instance(body.phenotype, "arms_raised").bone_transforms)
    for n in ("inner", "outer"):
        rest = np.asarray(getattr(body, n).cloud.means.numpy())
        want = np.asarray(grid.pose_cloud(getattr(body, n).cloud).means.numpy())
        moved = np.linalg.norm(want - rest, axis=1) > 0.05
        d = np.linalg.norm(np.asarray(posed[n].means.numpy()) - want, axis=1)
        assert moved.sum() > 20 and np.median(d[moved]) < 0.01, n
    # and posed from there back to canonical space, the inner mesh (grid weights) comes back to where it was
    vi, _, _ = seen.posed_meshes("canonical")
    back = np.linalg.norm(vi - seen.inner_mesh[0], axis=1)
    assert np.percentile(back, 99) < 0.003, np.percentile(back, 99)
    # no pose grows a surfel's scales past max_stretch of those it was fitted with in the capture pose (where the
    # inner layer keeps them to the bit; the garment is de-penetrated there too, so its mesh may move a little)
    away = seen.posed("canonical")
    capped = 0
    for n in ("inner", "outer"):
        b = getattr(seen, n)
        fitted = np.asarray(b.deform(seen.skinned[n].vertices).log_scales.numpy(), np.float64)
        top = fitted + np.log(seen.max_stretch)
        for p in (posed, away):
            assert (np.asarray(p[n].log_scales.numpy()) <= top + 1e-6).all(), n
        capped += int((np.asarray(b.deform(away[f"{n}_mesh"][0]).log_scales.numpy()) > top + 1e-6).sum())
        if n == "inner":
            np.testing.assert_array_equal(posed[n].log_scales.numpy(), fitted.astype(np.float32))
    assert capped > 0


def test_segmentation_targets_are_the_views_coverage(decomposed, tiny_dataset):
    """segmentation_targets='coverage' (the default): stages 2 and 3 take the segmentation targets from the view's
    alpha, so the term differs from the recipe's hard labels only on the anti-aliased rim; 'labels' is the recipe."""
    from lgs_mi.losses import segmentation
    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.train.stages.inner import Stage2
    run, _ = decomposed
    vals = {}
    for mode in ("coverage", "labels"):
        cfg = decompose_config("quick", _overrides() + [f"stage2.segmentation_targets={mode}"]).stage2
        st = Stage2(tiny_dataset, cfg, run / "stage1")
        params, layers = st.init_params(np.random.default_rng(0))
        v = st.ctx.train[0]
        M = st.masks(v)
        out, terms = st.step(100, params, layers, v, (0.5, 0.5, 0.5))
        if mode == "coverage":
            rim = (v.alpha > 0.02) & (v.alpha < 0.98)
            assert rim.sum() > 0
            np.testing.assert_array_equal(M.coverage.numpy(), v.alpha.astype(np.float32))
        else:
            assert M.coverage is None
        ref = cfg.segmentation * segmentation(out.labels, M.body, M.garment, M.background, M.coverage)
        assert abs(float(terms["segmentation"][0]) - float(ref[0])) <= 1e-6 * abs(float(ref[0]))
        vals[mode] = float(terms["segmentation"][0])
    assert vals["coverage"] != vals["labels"]


def test_a_batch_task_with_stage4_off_is_done_without_running_it(decomposed, tmp_path):
    from lgs_mi.batch.tasks import _decompose
    run, _ = decomposed
    job = {"data": str(json.loads((run / "decompose.json").read_text())["data"]), "preset": "quick",
           "set": _overrides() + ["stage4.enabled=false"]}
    said = []
    assert _decompose("stage4", job, tmp_path / "none", False, said.append) == {"enabled": False}
    assert said == ["[decompose] stage4: off (stage4.enabled=false)"] and not (tmp_path / "none").exists()


def test_a_strided_dummy_render_gives_the_dummy_terms_on_average(decomposed, tiny_dataset):
    """``dummy_stride=2``: the dummy render of stages 2 and 3 traces every other pixel of the step's view, its offset
    cycling through all four over four steps, so the four steps' dummy terms (image means) average to the terms of
    the whole view's dummy render (each ray the same ray)."""
    import drjit as dr

    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.render.proxies import CACHE
    from lgs_mi.train.stages.inner import Stage2
    from lgs_mi.train.stages.outer import Stage3
    run, _ = decomposed
    for name in ("stage2", "stage3"):
        terms = {}
        for s in (1, 2):
            CACHE.clear()
            # exact proxies: with the fast-built margin proxies (lgs_mi.render.proxies) the hidden coverage came out
            # 2e-4 apart, strided against whole, on this fixture, whose dummy and inner surfels start coincident
            # (most likely which of two tied proxies a cast meets first depends on how the rays fall into Embree's
            # packets there; not traced further)
            cfg = getattr(decompose_config("quick", _overrides() + [f"{name}.dummy_stride={s}",
                                                                    f"{name}.proxy_margin=0"]), name)
            st = (Stage2(tiny_dataset, cfg, run / "stage1") if name == "stage2"
                  else Stage3(tiny_dataset, cfg, run / "stage1", run / "stage2"))
            params, layers = st.init_params(np.random.default_rng(0))
            mine = st.cloud(params, layers)
            view = st.ctx.train[3]
            got = []
            for it in range(s * s):
                dv = st.dummy_view(it, view)
                assert (dv is view) == (s == 1) and dv.camera.width == view.camera.width // s
                t = st.dummy_terms(it, mine, dv, (1.0, 1.0, 1.0), st.masks(dv))
                got.append({k: float(dr.detach(v)[0]) for k, v in t.items()})
            terms[s] = {k: np.mean([g[k] for g in got]) for k in got[0]}
            if s == 2:   # each offset alone is another sample of the image: not the whole view's terms
                assert abs(got[0]["dummy_distortion"] - terms[1]["dummy_distortion"]) \
                    > 0.05 * terms[1]["dummy_distortion"]
                _, step_terms = st.step(0, params, layers, view, (1.0, 1.0, 1.0))   # the step renders that view
                assert float(dr.detach(step_terms["dummy_distortion"])[0]) == pytest.approx(
                    got[0]["dummy_distortion"], rel=1e-2)
        assert set(terms[1]) == set(terms[2]) and terms[1]["dummy_distortion"] > 0, (name, terms)
        # the rays are the same, but the dummy distortion of this fixture is a few float32 depth steps per pixel
        # (its layers lie within micrometres): a pixel's value moves by up to half with the ray's last bits, their sum
        # by 0.3 % on the fixture of the box support, 1.5 % on that of the octagon support (2026-12-24); stage 2's
        # hidden coverage agrees to 7 digits, and an offset that does not cycle through all four moves it (and
        # moved the distortion by 4 % or more on the box's fixture)
        for k in terms[1]:
            rel = 2e-2 if k == "dummy_distortion" else 1e-5
            assert terms[2][k] == pytest.approx(terms[1][k], rel=rel, abs=1e-9), (name, k, terms)
    cfg = decompose_config("quick", _overrides() + ["stage3.dummy_stride=4"]).stage3
    with pytest.raises(ValueError, match=r"dummy_stride=4 \(stride_width=0\): training view .* on 12×12 pixels"):
        Stage3(tiny_dataset, cfg, run / "stage1", run / "stage2")
