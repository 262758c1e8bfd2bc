"""Stage trainer and stage 1 on the tiny scene: learning, checkpoint/resume, bad input, the optimizer."""
from pathlib import Path

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from lgs_mi.train.config import stage1_config
from lgs_mi.train.optim import Adam, exp_schedule



def _cfg(**kw):
    ov = ["iterations=40", "surfels=2500", "eval_every=40", "checkpoint_every=20", "eval_views=3",
          "densify.start=10", "densify.interval=10", "densify.stop=30", "resolution_scale=1.0",
          "loss.distortion_from=20", "loss.normal_from=25", "grid_resolution=48", "densify.max_surfels=4000"]
    ov += [f"{k}={v}" for k, v in kw.items()]
    return stage1_config("quick", overrides=ov)


def test_adam_matches_reference_update():
    p = mi.TensorXf(np.array([[1.0, -2.0]], np.float32))
    dr.enable_grad(p)
    opt = Adam({"x": 0.1})
    ref = np.array([[1.0, -2.0]])
    m = v = np.zeros((1, 2))
    for t in range(1, 4):
        loss = dr.sum(dr.square(p.array - 3.0))
        dr.backward(loss)
        g = 2 * (ref - 3.0)
        p = opt.step({"x": p})["x"]
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        ref = ref - 0.1 * (m / (1 - 0.9 ** t)) / (np.sqrt(v / (1 - 0.999 ** t)) + 1e-15)
        np.testing.assert_allclose(p.numpy(), ref, rtol=1e-5)
    f = exp_schedule(1e-2, 1e-4, 100)
    assert abs(f(0) - 1e-2) < 1e-12 and abs(f(100) - 1e-4) < 1e-12 and abs(f(50) - 1e-3) < 1e-9


def test_stage1_learns(tiny_dataset, tmp_path):
    from lgs_mi.train.stages.whole import Stage1
    from lgs_mi.train.trainer import Trainer
    cfg = _cfg(iterations=100, **{"lr.sh": 0.02, "densify.stop": 60})
    stage = Stage1(tiny_dataset, cfg)
    tr = Trainer(stage, cfg, tmp_path / "run", progress=False)
    before = stage.evaluate(tr.params, tr.layers)["mean"]["psnr_masked"]
    tr.train()
    after = stage.evaluate(tr.params, tr.layers)["mean"]["psnr_masked"]
    assert after > before + 3.0, (before, after)  # held-out views, inside the subject
    assert any("cloned" in h for h in tr.history)  # densification ran
    assert "distortion" in tr.history[-1] and "normal" in tr.history[-1]


def test_stage1_run_writes_its_outputs(tiny_dataset, tmp_path):
    from lgs_mi.train.stages.whole import run_stage1
    m = run_stage1(tiny_dataset, tmp_path / "run", _cfg(iterations=20, checkpoint_every=10, eval_every=10),
                   progress=False)
    assert len(m["evals"]) == 2 and m["iterations"] == 20
    for f in ("checkpoint.npz", "metrics.json", "loss.png", "views.png", "report.html", "surfels_canonical.ply",
              "surfels_posed.ply", "config.json"):
        assert (tmp_path / "run" / f).is_file(), f
    with pytest.raises(ValueError, match="holds a run already"):
        run_stage1(tiny_dataset, tmp_path / "run", _cfg(), progress=False)


def test_resume_continues_the_same_run(tiny_dataset, tmp_path):
    """At the default thread count (at least 2 here): two uninterrupted runs of a seed, and a run interrupted after
    its checkpoint and resumed, agree to the bit (losses, surfels, densification)."""
    from lgs_mi.train.stages.whole import Stage1
    from lgs_mi.train.trainer import Trainer
    cfg = _cfg(iterations=30, checkpoint_every=15)
    threads = dr.thread_count()
    dr.set_thread_count(max(2, threads))
    try:
        a = Trainer(Stage1(tiny_dataset, cfg), cfg, tmp_path / "a", progress=False)
        a.train()
        a2 = Trainer(Stage1(tiny_dataset, cfg), cfg, tmp_path / "a2", progress=False)
        a2.train()
        b = Trainer(Stage1(tiny_dataset, cfg), cfg, tmp_path / "b", progress=False)
        b.train(until=15)  # "interrupted" after its checkpoint at 15
        c = Trainer(Stage1(tiny_dataset, cfg), cfg, tmp_path / "b", progress=False)
        c.load()
        assert c.it == 15
        c.train()
    finally:
        dr.set_thread_count(threads)
    la, la2, lc = ([h["loss"] for h in t.history] for t in (a, a2, c))
    assert len(la) == len(lc) == 30
    assert la == la2 and lc == la
    assert len(c.layers) == len(a.layers)
    for k, v in a.params.items():
        np.testing.assert_array_equal(np.asarray(c.params[k].numpy()), np.asarray(v.numpy()))
        np.testing.assert_array_equal(np.asarray(a2.params[k].numpy()), np.asarray(v.numpy()))


def test_a_killed_and_resumed_run_reports_the_uninterrupted_run(tiny_dataset, tmp_path, monkeypatch):
    """run_stage killed between a checkpoint and its evaluation, then resumed: the same evaluations, history and
    config.json as the uninterrupted run; a changed setting is refused; the checkpoint holds no pickle."""
    import json

    from lgs_mi.train.checkpoint import read_checkpoint
    from lgs_mi.train.run import run_stage
    from lgs_mi.train.stages.whole import Stage1
    cfg = _cfg(iterations=30, checkpoint_every=10, eval_every=10, **{"densify.stop": 20})
    threads = dr.thread_count()
    dr.set_thread_count(max(2, threads))   # bit-exact at any thread count (render.gather)
    try:
        ma = run_stage(Stage1(tiny_dataset, cfg), cfg, tmp_path / "a", tiny_dataset, progress=False)
        calls, orig = [], Stage1.evaluate

        def killed(self, *a, **k):
            calls.append(1)
            if len(calls) == 2:
                raise KeyboardInterrupt   # after the checkpoint at 20, before its evaluation
            return orig(self, *a, **k)
        monkeypatch.setattr(Stage1, "evaluate", killed)
        with pytest.raises(KeyboardInterrupt):
            run_stage(Stage1(tiny_dataset, cfg), cfg, tmp_path / "b", tiny_dataset, progress=False)
        monkeypatch.setattr(Stage1, "evaluate", orig)
        mb = run_stage(Stage1(tiny_dataset, cfg), cfg, tmp_path / "b", tiny_dataset, resume=True, progress=False)
        # resuming a finished run changes nothing
        mc = run_stage(Stage1(tiny_dataset, cfg), cfg, tmp_path / "b", tiny_dataset, resume=True, progress=False)
    finally:
        dr.set_thread_count(threads)
    assert [e["it"] for e in ma["evals"]] == [10, 20, 30]
    assert mb["evals"] == ma["evals"] == mc["evals"]
    assert mb["final"]["mean"] == ma["final"]["mean"]
    assert mb["seconds"] > 0 and mc["seconds"] == mb["seconds"]   # all parts counted, the finished run unchanged
    # the history is the same but for the proxy build times (wall clock)
    ha, hb = ([{k: v for k, v in h.items() if k != "proxy_ms"} for h in json.loads((tmp_path / r / "history.json")
               .read_text())] for r in "ab")
    assert ha == hb and len(ha) == 30
    assert json.loads((tmp_path / "a" / "config.json").read_text())["config"] == \
        json.loads((tmp_path / "b" / "config.json").read_text())["config"]
    with pytest.raises(ValueError, match="own settings.*surfels: 2500 -> 2000"):
        cfg2 = _cfg(iterations=30, checkpoint_every=10, eval_every=10, surfels=2000, **{"densify.stop": 20})
        run_stage(Stage1(tiny_dataset, cfg2), cfg2, tmp_path / "b", tiny_dataset, resume=True, progress=False)
    with np.load(tmp_path / "b" / "checkpoint.npz", allow_pickle=False) as d:
        assert "state.json" in d.files
    (tmp_path / "b" / "checkpoint.npz").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="checkpoint.npz is damaged"):
        read_checkpoint(tmp_path / "b" / "checkpoint.npz")


def test_held_out_evaluations_change_nothing_the_training_makes(tiny_dataset, tmp_path):
    """The quick presets evaluate once, at the end (train.config): a run evaluated every 10 iterations ends with the
    surfels and final scores of one evaluated only at its end (evaluation draws no random numbers, and the proxies
    it leaves are dropped at the checkpoint after it)."""
    from lgs_mi.train.run import run_stage
    from lgs_mi.train.stages.whole import Stage1
    runs = {}
    for every in (10, 30):
        cfg = _cfg(iterations=30, checkpoint_every=10, eval_every=every, **{"densify.stop": 20})
        runs[every] = run_stage(Stage1(tiny_dataset, cfg), cfg, tmp_path / str(every), tiny_dataset, progress=False)
    assert [e["it"] for e in runs[10]["evals"]] == [10, 20, 30] and [e["it"] for e in runs[30]["evals"]] == [30]
    assert runs[10]["final"]["mean"] == runs[30]["final"]["mean"]
    assert (tmp_path / "10" / "surfels_canonical.ply").read_bytes() == \
        (tmp_path / "30" / "surfels_canonical.ply").read_bytes()


def test_a_nan_stop_names_a_checkpoint_only_if_there_is_one(tiny_dataset, tmp_path):
    from lgs_mi.train.stages.whole import Stage1
    from lgs_mi.train.trainer import NaNError, Trainer
    cfg = _cfg(iterations=10, checkpoint_every=5)
    st = Stage1(tiny_dataset, cfg)
    tr = Trainer(st, cfg, tmp_path / "n", progress=False)
    good = st.step

    def nan_step(*a, **k):   # a loss that goes non-finite
        out, terms = good(*a, **k)
        return out, {name: v * float("nan") for name, v in terms.items()}
    st.step = nan_step
    with pytest.raises(NaNError, match="no checkpoint was written yet"):
        tr.train()
    st.step = good
    tr.train(until=5)
    st.step = nan_step
    with pytest.raises(NaNError, match=r"checkpoint.npz \(iteration 5; --resume"):
        tr.train()


def test_bad_inputs(tiny_dataset, tmp_path):
    from lgs_mi.train.stages.whole import Stage1
    with pytest.raises(ValueError, match="unknown key"):
        stage1_config("quick", overrides=["iterationz=3"])
    with pytest.raises(ValueError, match="unknown preset"):
        stage1_config("fast")
    bad = tmp_path / "nobody"
    import shutil
    shutil.copytree(tiny_dataset, bad)
    (bad / "body.json").unlink()
    with pytest.raises(ValueError, match="body.json"):
        Stage1(bad, _cfg())
    (bad / "transforms.json").write_text("{}")
    with pytest.raises(ValueError, match="transforms.json: 'w' must be a positive integer"):
        Stage1(bad, _cfg())


def test_mesh_of_a_run_and_its_evaluation(tiny_dataset, tmp_path):
    import trimesh
    from lgs_mi.mesh.evaluate import geometry_metrics
    from lgs_mi.pipeline.mesh import run_mesh
    from lgs_mi.train.stages.whole import run_stage1
    run_stage1(tiny_dataset, tmp_path / "run", _cfg(iterations=30, eval_every=30, **{"lr.sh": 0.02}), progress=False)
    m = run_mesh(tmp_path / "run", resolution=96, progress=lambda *a: None)
    canon = trimesh.load(tmp_path / "run" / "mesh" / "canonical.ply", process=False)
    assert canon.volume > 0.03  # outward faces, a body-sized closed surface (m³)
    for f in ("posed.ply", "garment_posed.ply", "garment_surfels.ply", "inner_surfels.ply", "mesh_metrics.json"):
        assert (tmp_path / "run" / "mesh" / f).is_file(), f
    assert m["garment_faces"] > 0 and m["garment_surfels"] > 0 and m["inner_surfels"] > 0
    assert m["chamfer_mm"] < 40 and 0 < m["garment_iou"] <= 1
    # the metric itself: a mesh against itself is perfect, against a 1 cm offset copy Chamfer ≈ 10 mm
    v, f = np.asarray(canon.vertices), np.asarray(canon.faces)
    assert geometry_metrics(v, f, v, f, n=20000, dense=400000)["chamfer_mm"] < 1.5
    off = geometry_metrics(v + 0.01 * canon.vertex_normals, f, v, f, n=20000, dense=400000)["chamfer_mm"]
    assert 8.5 < off < 11.5, off


@pytest.fixture(scope="module")
def tiny_sd_paths(tmp_path_factory):
    import sys
    sys.path.insert(0, str(Path(__file__).parent))
    from tiny_sd import make_tiny_sd
    return make_tiny_sd(tmp_path_factory.mktemp("sd"))


def _sds_cfg(paths, **kw):
    g = {"guidance.prior": "sd", "guidance.sd_path": paths["sd_path"], "guidance.sd_resolution": 64,
         "guidance.controlnet_path": paths["controlnet_path"], "guidance.taesd_path": paths["taesd_path"],
         "guidance.start": -1, "guidance.weight": 0.01, "guidance.batch": 2, "guidance.cameras.resolution": 32}
    return _cfg(**{**g, **kw})


def test_stage1_with_sds_guidance_moves_surfels_and_resumes(tiny_dataset, tiny_sd_paths, tmp_path):
    """SDS alone (image losses off) moves the surfels; the run resumes to the same SDS draws and losses."""
    from lgs_mi.train.stages.whole import Stage1
    from lgs_mi.train.trainer import Trainer
    cfg = _sds_cfg(tiny_sd_paths, iterations=2, **{"loss.l1": 0.0, "loss.dssim": 0.0, "densify.start": 0,
                                                   "densify.stop": 0})
    st = Stage1(tiny_dataset, cfg)
    assert st.guidance.startswith("stable-diffusion")
    tr = Trainer(st, cfg, tmp_path / "sds_only", progress=False)
    before = tr.params["means"].numpy().copy()
    tr.train()
    assert all("sds" in h for h in tr.history)
    assert np.abs(tr.params["means"].numpy() - before).max() > 0
    last = st.sds.last
    assert last["pose"] in ("canonical", "sds") and len(last["t"]) == 2
    # resume: same SDS timesteps and losses as an uninterrupted run
    cfg = _sds_cfg(tiny_sd_paths, iterations=4, checkpoint_every=2, **{"densify.start": 0, "densify.stop": 0})
    a = Trainer(Stage1(tiny_dataset, cfg), cfg, tmp_path / "a", progress=False)
    a.train()
    b = Trainer(Stage1(tiny_dataset, cfg), cfg, tmp_path / "b", progress=False)
    b.train(until=2)
    c = Trainer(Stage1(tiny_dataset, cfg), cfg, tmp_path / "b", progress=False)
    c.load()
    c.train()
    np.testing.assert_allclose([h["loss"] for h in c.history], [h["loss"] for h in a.history], rtol=2e-3)
    np.testing.assert_allclose([h["sds"] for h in c.history], [h["sds"] for h in a.history], rtol=2e-3)


def _rigid(w, tau, centre):
    """numpy x -> R(w)(x - c) + c + tau as a 4x4, R from the unit quaternion normalise(1, w/2)."""
    th = np.linalg.norm(w)
    q = np.array([1.0, *(0.5 * np.asarray(w))]) / np.sqrt(1 + 0.25 * th ** 2)
    a, b, c, d = q
    R = np.array([[a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
                  [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
                  [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(centre) + np.asarray(tau) - R @ np.asarray(centre)
    return T


def test_camera_correction_is_a_camera_motion_with_exact_gradients():
    """Moving the scene by δ = (ω, τ) and the camera by the same rigid motion gives the same image, and the
    moved surfels' gradient with respect to δ matches central differences."""
    import drjit as dr
    import mitsuba as mi

    from lgs_mi.render import RenderOptions, render
    from lgs_mi.render.camera import Camera
    from lgs_mi.shapes import humanoid
    from lgs_mi.train.camera_refine import rigid_cloud
    cloud = humanoid(6000, garment=False, seed=0)[0]
    centre = np.array([0.0, 0.0, 0.9])
    cam = Camera.look_at(centre + [0.3, -2.4, 0.2], centre, width=64, height=64, fov_y_deg=45)
    opts = RenderOptions(K=64, background=(1.0, 1.0, 1.0), lowpass_extent=0.02)
    w, tau = np.array([0.004, -0.003, 0.006]), np.array([0.004, -0.002, 0.003])
    d = mi.Float(np.r_[w, tau].astype(np.float32))
    moved = render(rigid_cloud(cloud, d, centre), Camera(cam.fx, cam.fy, cam.cx, cam.cy, 64, 64,
                                                          _rigid(w, tau, centre) @ cam.c2w), opts).numpy("rgb")
    ref = render(cloud, cam, opts).numpy("rgb")
    # float32 ray casts: a handful of silhouette pixels may flip a surfel across the 1/255 alpha threshold
    diff = np.abs(moved - ref).max(-1)
    assert diff.mean() < 1e-4 and (diff > 1e-3).sum() <= 8
    # gradient of the moved surfels (centres and frames; the renderer's own gradients are checked by
    # `lgs-mi validate renderer`) with respect to δ, against central differences
    from lgs_mi.render.surfel_math import quat_to_frame
    rng = np.random.default_rng(1)
    small = cloud.subset(np.arange(200))
    wm = mi.Float(rng.normal(size=600).astype(np.float32))
    wf = [mi.Vector3f(*[mi.Float(rng.normal(size=200).astype(np.float32)) for _ in range(3)]) for _ in range(3)]

    def f(dd):
        c = rigid_cloud(small, dd, centre)
        fr = quat_to_frame(dr.unravel(mi.Vector4f, c.quats.array))
        return dr.sum(c.means.array * wm) + sum(dr.sum(dr.dot(a, b)) for a, b in zip(fr, wf))

    dd = mi.Float(np.zeros(6, np.float32))
    dr.enable_grad(dd)
    dr.backward(f(dd))
    g = dd.grad.numpy()
    h = 1e-3
    for i in range(6):
        e = np.zeros(6, np.float32)
        e[i] = h
        with dr.suspend_grad():
            fd = (float(f(mi.Float(e))[0]) - float(f(mi.Float(-e))[0])) / (2 * h)
        assert abs(fd - g[i]) <= 2e-3 * max(1.0, abs(fd)), (i, fd, g[i])


def test_camera_refinement_trains_aligns_and_resumes(tiny_dataset, tmp_path):
    from lgs_mi.train.stages.whole import Stage1
    from lgs_mi.train.trainer import Trainer
    cfg = _cfg(iterations=6, checkpoint_every=3, eval_views=2, **{"camera_refine.enabled": "on",
                                                                 "camera_refine.align_steps": 3,
                                                                 "densify.start": 0, "densify.stop": 0})
    a = Trainer(Stage1(tiny_dataset, cfg), cfg, tmp_path / "a", progress=False)
    a.train()
    moved = np.abs(a.stage.views_fix.delta).sum(1) > 0
    assert moved.sum() == 6                      # one view per iteration, each corrected once
    ev = a.stage.evaluate(a.params, a.layers)
    assert set(ev["camera_refine"]) == {"train", "test_alignment"}
    assert len(a.stage.test_fix) == 2
    b = Trainer(Stage1(tiny_dataset, cfg), cfg, tmp_path / "b", progress=False)
    b.train(until=3)
    c = Trainer(Stage1(tiny_dataset, cfg), cfg, tmp_path / "b", progress=False)
    c.load()
    c.train()
    # the corrections' gradients are summed order-free (render.gather), so the resumed run is the same bits
    np.testing.assert_array_equal(c.stage.views_fix.delta, a.stage.views_fix.delta)
    assert Stage1(tiny_dataset, _cfg()).views_fix is None      # 'auto' is off on a synthetic dataset


def test_train_azimuth_keeps_front_views_and_scores_the_rest_apart(tiny_dataset, tmp_path):
    from lgs_mi.train.stages.whole import Stage1
    from lgs_mi.train.trainer import Trainer
    full = Stage1(tiny_dataset, _cfg())
    cfg = _cfg(train_azimuth=60.0, eval_views=6)
    st = Stage1(tiny_dataset, cfg)
    az = [st.ctx.azimuth(v) for v in full.train]
    assert len(st.train) == sum(abs(a) <= 60.0 for a in az) and 0 < len(st.train) < len(full.train)
    assert all(abs(st.ctx.azimuth(v)) <= 60.0 for v in st.train)
    tr = Trainer(st, cfg, tmp_path / "run", progress=False)
    ev = st.evaluate(tr.params, tr.layers)
    n_cov = sum(r["covered"] for r in ev["views"])
    assert ev["mean_covered"]["views"] == n_cov and ev["mean_uncovered"]["views"] == len(ev["views"]) - n_cov
    unc = [r["psnr_masked"] for r in ev["views"] if not r["covered"]]
    assert abs(ev["mean_uncovered"]["psnr_masked"] - np.mean(unc)) < 1e-9
    with pytest.raises(ValueError, match="train_azimuth: -1.0 is out of range; allowed: a number > 0 and <= 180"):
        Stage1(tiny_dataset, _cfg(train_azimuth=-1.0))


def test_sds_views_at_half_size_keep_the_low_pass_of_the_full_size(tiny_dataset):
    """``guidance.cameras.lowpass_scale``: a 24² SDS view with 48²'s low-pass is, ray for ray, the 48² view
    (principal point moved half a pixel) at every other pixel: the same proxy floor, the screen-space σ halved."""
    import dataclasses

    from lgs_mi.guidance.cameras import SDSCameraSampler, orbit_camera
    from lgs_mi.train.context import SubjectContext
    from lgs_mi.train.stages.base import sample_on_mesh
    from lgs_mi.surfels import SurfelCloud
    half = SubjectContext(tiny_dataset, _cfg(**{"guidance.cameras.resolution": 24,
                                                "guidance.cameras.lowpass_scale": 2.0}))
    full = SubjectContext(tiny_dataset, _cfg(**{"guidance.cameras.resolution": 48,
                                                "guidance.cameras.lowpass_scale": 1.0}))
    assert half.sds_lowpass_extent == pytest.approx(full.sds_lowpass_extent, rel=1e-12)
    rng = np.random.default_rng(0)
    p = sample_on_mesh(half.can.vertices, half.can.faces, 1500, rng, 0.7, 0.8, rgb=rng.random((1500, 3)))
    cloud = SurfelCloud.from_numpy(p["means"].numpy(), p["quats"].numpy(), p["log_scales"].numpy(),
                                   p["opacity_logits"].numpy(), sh=p["sh"].numpy())
    target = half.can.vertices.mean(0)
    sampled = SDSCameraSampler(half.cfg.guidance.cameras, target, 1.7).sample(rng, 3)
    assert [v.camera.lowpass_scale for v in sampled] == [2.0, 2.0, 2.0]   # what the hook renders carries the scale
    small = orbit_camera(target, 1.8, 30.0, 10.0, 60.0, 24, lowpass_scale=2.0)
    big = orbit_camera(target, 1.8, 30.0, 10.0, 60.0, 48)
    big = dataclasses.replace(big, cx=big.cx - 0.5, cy=big.cy - 0.5)
    a = half.render(cloud, small, (1.0, 1.0, 1.0), pose="canonical", exact=True)
    b = full.render(cloud, big, (1.0, 1.0, 1.0), pose="canonical", exact=True)
    assert a.stats["lowpass_extent"] == pytest.approx(b.stats["lowpass_extent"], rel=1e-12)
    ra, rb = a.numpy("rgb"), b.numpy("rgb")[::2, ::2]
    assert (ra < 0.99).mean() > 0.1                     # the figure fills a good part of the frame
    np.testing.assert_allclose(ra, rb, atol=2e-4)
    np.testing.assert_allclose(a.numpy("alpha"), b.numpy("alpha")[::2, ::2], atol=2e-4)


def test_a_strided_training_view_is_the_whole_view_at_every_sth_pixel(tiny_dataset, tmp_path):
    """``View.strided`` / ``Camera.strided``: every s-th pixel of a training view from an offset renders, ray for ray,
    as the whole view there (the same rays, the whole view's screen-space low-pass), and its images are the
    dataset's pixels there; the trainer strides views wider than ``stride_width`` only before ``stride_until``."""
    from lgs_mi.surfels import SurfelCloud
    from lgs_mi.train.stages.base import sample_on_mesh
    from lgs_mi.train.stages.whole import Stage1
    from lgs_mi.train.trainer import Trainer
    st = Stage1(tiny_dataset, _cfg())
    rng = np.random.default_rng(1)
    p = sample_on_mesh(st.ctx.can.vertices, st.ctx.can.faces, 1500, rng, 0.7, 0.8, rgb=rng.random((1500, 3)))
    cloud = SurfelCloud.from_numpy(p["means"].numpy(), p["quats"].numpy(), p["log_scales"].numpy(),
                                   p["opacity_logits"].numpy(), sh=p["sh"].numpy())
    view = st.train[2]
    whole = st.ctx.render(cloud, view.camera, (1.0, 1.0, 1.0), exact=True)
    for s, x0, y0 in ((2, 1, 0), (2, 0, 1), (3, 2, 1)):
        sv = view.strided(s, x0, y0)
        h, w = view.camera.height // s, view.camera.width // s
        assert (sv.camera.width, sv.camera.height, sv.camera.lowpass_scale) == (w, h, float(s))
        assert sv.name == view.name and sv.key != view.key
        rows, cols = slice(y0, y0 + s * h, s), slice(x0, x0 + s * w, s)
        for a, b in ((sv.rgb, view.rgb), (sv.alpha, view.alpha), (sv.labels, view.labels)):
            np.testing.assert_array_equal(a, b[rows, cols])
        part = st.ctx.render(cloud, sv.camera, (1.0, 1.0, 1.0), exact=True)
        assert (part.numpy("alpha") > 0.5).mean() > 0.1                # the figure fills a good part of the frame
        for ch in ("rgb", "alpha", "depth"):   # float32 rays from other intrinsics: a hit at a proxy's edge may flip
            d = np.abs(part.numpy(ch) - whole.numpy(ch)[rows, cols])
            assert np.quantile(d, 0.99) <= 2e-4 and d.max() <= 2e-3, (s, x0, y0, ch, np.quantile(d, 0.99), d.max())
    # per-view tensors are the strided view's own: the targets, and the masks (the whole view's at its pixels, with
    # the whole view's garment dilation: 2 px here, which rounded at the strided size would be 1)
    from lgs_mi.train.stages.layered import cached_masks, view_masks
    sv = view.strided(3, 2, 1)
    assert st.ctx.target(view)[0].shape == (48, 48, 3) and st.ctx.target(sv)[0].shape == (16, 16, 3)
    cache, dil = {}, 1 + 2 * 2 * 1024 / 48
    whole = view_masks(view.labels, dil, view.alpha)
    assert 0 < whole.garment_fraction and whole.body_fraction < view_masks(view.labels, 0.0).body_fraction
    got = cached_masks(cache, sv, "coverage", dil)
    assert cached_masks(cache, view, "coverage", dil).body.shape == (48, 48, 1)
    for k in ("body", "garment", "background", "coverage"):
        np.testing.assert_array_equal(getattr(got, k).numpy(), sv.take(getattr(whole, k).numpy()), err_msg=k)
    # a strided view of a strided view is the view strided once by the product (camera, images, masks)
    twice, once = view.strided(2, 1, 0).strided(2, 1, 1), view.strided(4, 3, 2)
    for f in ("fx", "fy", "cx", "cy", "width", "height", "lowpass_scale"):
        assert getattr(twice.camera, f) == pytest.approx(getattr(once.camera, f), rel=1e-12), f
    np.testing.assert_array_equal(twice.rgb, once.rgb)
    for k in ("body", "garment", "coverage"):
        np.testing.assert_array_equal(getattr(cached_masks(cache, twice, "coverage", dil), k).numpy(),
                                      getattr(cached_masks(cache, once, "coverage", dil), k).numpy(), err_msg=k)
    # the trainer: a stride of ceil(48 / 23) = 3 before stride_until, drawn from its rng; whole views after it
    cfg = _cfg(stride_width=view.camera.width // 2 - 1, stride_until=0.5)
    tr = Trainer(Stage1(tiny_dataset, cfg), cfg, tmp_path / "run", progress=False)
    tr.train(until=2)
    assert tr.it == 2 and np.isfinite(tr.history[-1]["loss"])
    tr.it = cfg.iterations // 2 - 1
    early = tr._strided(view)
    assert (early.camera.width, early.camera.lowpass_scale) == (view.camera.width // 3, 3.0)
    state = tr.rng.bit_generator.state
    tr.it += 1
    assert tr._strided(view) is view and tr.rng.bit_generator.state == state   # whole again, nothing drawn
    with pytest.raises(ValueError, match=r"stride_width=8: training view .* on 8×8 pixels \(stride 6\)"):
        Trainer(Stage1(tiny_dataset, cfg), _cfg(stride_width=8), tmp_path / "run2", progress=False)


def test_a_sigkilled_run_resumes_to_the_same_bits(tiny_dataset, tmp_path):
    """The real thing, at the default thread count: ``lgs-mi train`` SIGKILLed after a checkpoint, resumed with
    ``--resume``, gives the uninterrupted run's metrics.json (wall-clock seconds aside), history.json (proxy build
    times aside), config.json and surfels, to the bit."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time
    sets = ["iterations=24", "surfels=1500", "checkpoint_every=6", "eval_every=12", "eval_views=2",
            "grid_resolution=24", "densify.start=4", "densify.interval=4", "densify.stop=16"]
    env = {k: v for k, v in os.environ.items() if k != "LGS_MI_THREADS"}

    def cmd(run, *extra):
        return [sys.executable, "-m", "lgs_mi.cli", "train", "stage1", "--data", str(tiny_dataset), "-o", str(run),
                "--preset", "quick", "--set", *sets, *extra]
    root = Path(__file__).resolve().parents[1]
    assert subprocess.run(cmd(tmp_path / "a"), env=env, cwd=root, capture_output=True).returncode == 0
    p = subprocess.Popen(cmd(tmp_path / "b"), env=env, cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while not (tmp_path / "b" / "checkpoint.npz").is_file() and p.poll() is None and time.time() - t0 < 300:
        time.sleep(0.02)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert p.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert not (tmp_path / "b" / "metrics.json").is_file()
    r = subprocess.run(cmd(tmp_path / "b", "--resume"), env=env, cwd=root, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr

    def clean(x):
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items() if "seconds" not in k and not k.endswith("_ms")}
        if isinstance(x, list):
            return [clean(v) for v in x]
        return x
    for name in ("metrics.json", "history.json", "config.json"):
        a, b = (clean(json.loads((tmp_path / r / name).read_text())) for r in "ab")
        assert a == b, name
    assert (tmp_path / "a" / "surfels_canonical.ply").read_bytes() == (tmp_path / "b" / "surfels_canonical.ply").read_bytes()


def test_a_run_saved_with_a_retired_setting_still_loads_and_resumes(tmp_path):
    """``views_per_step`` was a setting no code read; config.json files of older runs still hold it: they load
    (``restore_config``) and resume (``refuse_changed_config``) as before."""
    import json
    from dataclasses import asdict

    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.train.config import Stage1Config, restore_config
    from lgs_mi.train.run import refuse_changed_config
    cfg = decompose_config("quick").stage1
    old = {**asdict(cfg), "views_per_step": 1}
    assert restore_config(Stage1Config(), old) == cfg
    info = {"stage": "stage1", "data": str(tmp_path), "config": asdict(cfg)}
    (tmp_path / "config.json").write_text(json.dumps({**info, "config": old}))
    refuse_changed_config(tmp_path, info)
    (tmp_path / "config.json").write_text(json.dumps({**info, "config": {**old, "iterations": 5}}))
    with pytest.raises(ValueError, match="iterations: 5 -> 900"):
        refuse_changed_config(tmp_path, info)
    # the decomposition's own guard (decompose.json: every stage's settings) reads them the same way
    from lgs_mi.train.run import config_changes
    whole = json.loads(json.dumps(asdict(decompose_config("quick"))))
    older = json.loads(json.dumps(whole))
    older["stage2"]["views_per_step"] = 1
    assert config_changes(older, whole) == []
    older["stage2"]["iterations"] = 7
    assert config_changes(older, whole) == [("stage2.iterations", 7, whole["stage2"]["iterations"])]


@pytest.mark.parametrize("key,where", [("segmentation_targets", "stage3"), ("skin_shading", "stage2"),
                                       ("behind_outer", "stage4"),
                                       ("guidance.cameras.lowpass_scale", "stage1")])
def test_a_run_saved_before_a_setting_existed_resumes_as_it_ran(tmp_path, key, where):
    """Settings that came later (``INTRODUCED``): a stage's config.json without one ran with its ``INTRODUCED``
    value (``segmentation_targets``: the recipe's 'labels'; ``skin_shading``: 'flat'; ``behind_outer``: 0, off;
    ``lowpass_scale``: 1, the SDS view's own low-pass):
    it loads so, resuming it with today's default is refused by name, and ``--set STAGE.KEY=VALUE`` resumes it; a
    whole decomposition's config without it differs by that key alone."""
    import json
    from dataclasses import asdict

    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.train.config import INTRODUCED, restore_config
    from lgs_mi.train.run import config_changes, refuse_changed_config
    def get(c, path):
        for part in path.split("."):
            c = c[part] if isinstance(c, dict) else getattr(c, part)
        return c

    group, _, name = key.rpartition(".")
    cfg = getattr(decompose_config("quick"), where)
    was, now = INTRODUCED[name], get(cfg, key)
    assert was != now
    old = asdict(cfg)
    (get(old, group) if group else old).pop(name)
    assert get(restore_config(type(cfg)(), old), key) == was
    info = {"stage": where, "data": str(tmp_path), "config": asdict(cfg)}
    (tmp_path / "config.json").write_text(json.dumps({**info, "config": old}))
    with pytest.raises(ValueError, match=f"{key}: {was!r} -> {now!r}"):
        refuse_changed_config(tmp_path, info)
    as_it_ran = getattr(decompose_config("quick", [f"{where}.{key}={was}"]), where)
    refuse_changed_config(tmp_path, {**info, "config": asdict(as_it_ran)})
    whole = json.loads(json.dumps(asdict(decompose_config("quick"))))
    older = json.loads(json.dumps(whole))
    (get(older[where], group) if group else older[where]).pop(name)
    assert config_changes(older, whole) == [(f"{where}.{key}", was, now)]
