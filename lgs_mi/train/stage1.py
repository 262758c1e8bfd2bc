"""Stage 1: one layer of surfels for the whole clothed subject, in canonical space, fitted to the training views.

Surfels are sampled by area on the canonical Anny body (recipe §1.7: LayerGS samples its canonical SMPL-X),
oriented along the surface normal, σ = 0.7·sqrt(area / N), opacity 0.5, grey. Each iteration poses them into the
observed pose with the skinning grid and renders one training view. Loss (recipe §3.4, 2DGS):
0.8·L1 + 0.2·(1 − SSIM) on the image composited over the step's background, plus λ_dist·distortion after
``distortion_from`` and λ_normal·normal consistency after ``normal_from``, both summed inside the subject's mask
and divided by the pixel count (2DGS's image mean).
Unless ``guidance.prior=none`` (the default is the embedded prior), an :class:`~lgs_mi.guidance.hook.SDSHook` adds
the SDS term (recipe §1.6-1.7: renders of the canonical layer in the canonical or the SDS pose from random SDS
cameras, the outer prompt).
"""
from __future__ import annotations

import hashlib
import sys
import time
from pathlib import Path

import numpy as np

from .. import backend
from .config import Stage1Config
from .data import load_dataset
from .strategy import DensifyStrategy


class Stage1:
    def __init__(self, data_dir, cfg: Stage1Config):
        backend.init()
        from ..body import body_model
        from ..body.canonical import canonical_setup
        self.cfg = cfg
        self.data_dir = Path(data_dir)
        self.train, self.test, body, meta = load_dataset(self.data_dir, cfg.resolution_scale, cfg.eval_views)
        self.dataset_id = meta.get("hash") or hashlib.sha256(
            (self.data_dir / "transforms.json").read_bytes()).hexdigest()[:16]
        bm = body_model()
        ph = body["phenotype"]
        self.can, self.obs, self.grid, self.poser = canonical_setup(bm, ph, body["pose"], cfg.grid_resolution)
        self.scene_centre = self.obs.vertices.mean(0)   # the observed body's centre: azimuths, camera corrections
        if cfg.train_azimuth < 180.0:
            self.train = [v for v in self.train if self.covered(v)]
            if not self.train:
                raise ValueError(f"train_azimuth={cfg.train_azimuth}: no training camera lies in that range")
        ext = np.ptp(self.obs.vertices, 0)
        self.extent = float(np.linalg.norm(ext)) / 2
        # 3DGS's spatial_lr_scale: 1.1 × the largest distance of a training camera from the cameras' centroid
        cc = np.array([v.camera.center for v in self.train])
        self.spatial_lr_scale = 1.1 * float(np.linalg.norm(cc - cc.mean(0), axis=1).max())
        cam0 = self.train[0].camera
        dist = float(np.linalg.norm(cam0.center - self.scene_centre))
        self.lowpass_extent = (1 / np.sqrt(2)) * dist / cam0.fx
        self.strategy = DensifyStrategy(cfg.densify, self.extent)
        self._targets: dict = {}
        self.extra_terms = []  # guidance hooks: hook(it, render) -> {name: term}
        self.guidance = "none"
        self._bm, self._ph = bm, ph
        self.kind = meta.get("kind", "synthetic")
        self.views_fix = None          # per-view camera corrections (estimated cameras)
        if cfg.camera_refine.active(self.kind):
            from .camera_refine import ViewCorrections
            self.views_fix = ViewCorrections([v.name for v in self.train], self.scene_centre, cfg.camera_refine,
                                             cfg.iterations)
        self.test_fix: dict = {}       # test-time alignment of held-out views (warm-started between evaluations)
        if cfg.guidance.validate().prior != "none":
            from ..guidance.hook import make_prior
            self.attach_guidance(make_prior(cfg.guidance))

    def azimuth(self, view) -> float:
        """Degrees of the view's camera around the subject, 0 = in front (−Y), counter-clockwise from above."""
        d = view.camera.center - self.scene_centre
        return float(np.degrees(np.arctan2(d[0], -d[1])))

    def covered(self, view) -> bool:
        return abs(self.azimuth(view)) <= self.cfg.train_azimuth

    def attach_guidance(self, prior) -> None:
        """Add the SDS term with ``prior`` (settings from ``cfg.guidance``), replacing any earlier one."""
        from ..body.canonical import Poser
        from ..guidance.hook import SDSHook
        from ..guidance.prior_data import SDS_POSE
        g = self.cfg.guidance.validate()
        sds_body = self._bm.instance(self._ph, SDS_POSE)
        self.sds_poser = Poser(self.grid, self.can.bone_transforms, sds_body.bone_transforms)
        c = g.cameras
        # one low-pass extent for every SDS view (the widest, farthest camera), so their proxies can be reused
        f_min = 0.5 * c.resolution / np.tan(np.radians(max(c.fovy)) / 2)
        self.sds_lowpass_extent = (1 / np.sqrt(2)) * max(c.distance) / f_min
        self.extra_terms = [SDSHook(g, prior, self.can, sds_body, stage="outer", seed=self.cfg.seed)]
        self.guidance = prior.describe()

    def init_params(self, rng):
        import mitsuba as mi
        import trimesh

        from ..geometry import quats_from_normals
        m = trimesh.Trimesh(self.can.vertices, self.can.faces, process=False)
        n = int(self.cfg.surfels)
        pts, fid = trimesh.sample.sample_surface(m, n, seed=int(rng.integers(1 << 31)))
        nrm = m.face_normals[fid]
        sigma = self.cfg.init_sigma * np.sqrt(m.area / n)
        logit = np.log(self.cfg.init_opacity / (1 - self.cfg.init_opacity))
        f32 = lambda a: mi.TensorXf(np.ascontiguousarray(a, np.float32))
        sh = np.zeros((n, (self.cfg.sh_degree + 1) ** 2, 3))
        params = {"means": f32(pts), "quats": f32(quats_from_normals(nrm, rng)),
                  "log_scales": f32(np.full((n, 2), np.log(sigma))), "opacity_logits": f32(np.full(n, logit)),
                  "sh": f32(sh)}
        self.strategy.reset_stats(n)
        return params, np.zeros(n, np.int64)

    def cloud(self, params, layers):
        import mitsuba as mi

        from ..surfels import SurfelCloud
        return SurfelCloud(params["means"], params["quats"], params["log_scales"], params["opacity_logits"],
                           params["sh"], mi.UInt32(layers.astype(np.uint32)))

    def _target(self, view):
        import mitsuba as mi
        if view.name not in self._targets:
            self._targets[view.name] = (mi.TensorXf(view.rgb), mi.TensorXf(view.alpha))
        return self._targets[view.name]

    def render(self, params, layers, camera, bg, exact: bool = False, delta=None):
        """Pose and render; training renders reuse margin proxies, ``exact`` ones (evaluation) never do;
        ``delta`` is a view's camera correction (``camera_refine``)."""
        from ..render import RenderOptions, render
        posed = self.poser.pose_cloud(self.cloud(params, layers))
        if delta is not None:
            from .camera_refine import rigid_cloud
            posed = rigid_cloud(posed, delta, self.scene_centre)
        c = self.cfg
        return render(posed, camera, RenderOptions(K=c.K, background=bg, lowpass_extent=self.lowpass_extent,
                                                   proxy_margin=0.0 if exact else c.proxy_margin,
                                                   proxy_max_age=c.proxy_max_age))

    def render_pose(self, params, layers, camera, bg, pose: str):
        """Render in the canonical pose (``'canonical'``) or the SDS pose (``'sds'``) — the SDS hook's views."""
        from ..render import RenderOptions, render
        cloud = self.cloud(params, layers)
        if pose == "sds":
            cloud = self.sds_poser.pose_cloud(cloud)
        c = self.cfg
        return render(cloud, camera, RenderOptions(K=c.K, background=bg, lowpass_extent=self.sds_lowpass_extent,
                                                   proxy_margin=c.proxy_margin, proxy_max_age=c.proxy_max_age))

    def after_backward(self, it: int) -> None:
        """The trainer's call after ``dr.backward``: steps the camera corrections (they have their own optimiser)."""
        if self.views_fix is not None:
            self.views_fix.step(it)

    def extra_state(self) -> dict:
        s = {f"hook{i}": h.state_dict() for i, h in enumerate(self.extra_terms) if hasattr(h, "state_dict")}
        if self.views_fix is not None:
            s["views_fix"] = self.views_fix.state_dict()
        s["test_fix"] = {k: v.tolist() for k, v in self.test_fix.items()}
        return s

    def load_extra_state(self, state: dict) -> None:
        for i, h in enumerate(self.extra_terms):
            if f"hook{i}" in state:
                h.load_state_dict(state[f"hook{i}"])
        if self.views_fix is not None and "views_fix" in state:
            self.views_fix.load_state_dict(state["views_fix"])
        self.test_fix = {k: np.asarray(v) for k, v in state.get("test_fix", {}).items()}

    def align_test_view(self, params, layers, v) -> np.ndarray:
        """Test-time alignment: δ of a held-out view fitted to its image (L1 over white), surfels frozen."""
        import drjit as dr
        import mitsuba as mi

        from ..losses import l1
        from .optim import adam_numpy
        c = self.cfg.camera_refine
        frozen = {k: mi.TensorXf(dr.detach(t)) for k, t in params.items()}
        d = np.array(self.test_fix.get(v.name, np.zeros(6)), np.float64)
        m, s2 = np.zeros(6), np.zeros(6)
        lr = np.array([c.align_lr_rotation] * 3 + [c.align_lr_translation] * 3)
        rgb_t, a_t = self._target(v)
        target = rgb_t * a_t + (1.0 - a_t)
        for k in range(c.align_steps):
            dd = mi.Float(d.astype(np.float32))
            dr.enable_grad(dd)
            out = self.render(frozen, layers, v.camera, (1.0, 1.0, 1.0), delta=dd)
            dr.backward(l1(out.rgb, target))
            g = np.asarray(dr.grad(dd).numpy(), np.float64)
            d = adam_numpy(d, g, m, s2, k + 1, lr)
        self.test_fix[v.name] = d
        return d

    def step(self, it, params, layers, view, bg):
        import mitsuba as mi

        from ..losses import depth_distortion, dssim, l1, normal_consistency
        delta = self.views_fix.variable(view.name) if self.views_fix is not None else None
        out = self.render(params, layers, view.camera, bg, delta=delta)
        rgb_t, a_t = self._target(view)
        bgt = mi.TensorXf(np.broadcast_to(np.asarray(bg, np.float32), view.rgb.shape).copy())
        target = rgb_t * a_t + bgt * (1.0 - a_t)
        L = self.cfg.loss
        terms = {"l1": L.l1 * l1(out.rgb, target), "dssim": L.dssim * dssim(out.rgb, target)}
        # geometric terms: summed inside the mask, divided by all pixels (2DGS takes the mean over the image of
        # terms that vanish off the subject), so their weights mean what they mean in 2DGS
        cover = float(view.alpha.mean())
        if L.distortion and it >= L.distortion_from:
            terms["distortion"] = (L.distortion * cover) * depth_distortion(out.distortion, a_t)
        if L.normal and it >= L.normal_from:
            terms["normal"] = (L.normal * cover) * normal_consistency(out.normal, out.depth, out.alpha, view.camera,
                                                                      a_t)
        for hook in self.extra_terms:
            terms.update(hook(it, lambda cam, bg, pose: self.render_pose(params, layers, cam, bg, pose)))
        out.stats_small = {"hits": out.stats["hits_per_hit_ray"],
                           "saturated": out.stats["saturated_fraction_of_hit_rays"],
                           "residual_T": out.stats["residual_T_mean"], "proxy_ms": out.stats["proxy_build_ms"]}
        return out, terms

    # ---- evaluation -----------------------------------------------------------------------------------
    def evaluate(self, params, layers, out_dir: Path | None = None) -> dict:
        import drjit as dr
        import mitsuba as mi

        from ..metrics import psnr, ssim
        from ..report import save_png
        rows = []
        align = self.views_fix is not None
        deltas = {v.name: self.align_test_view(params, layers, v) for v in self.test} if align else {}
        with dr.suspend_grad():
            for v in self.test:
                d = mi.Float(deltas[v.name].astype(np.float32)) if align else None
                o = self.render(params, layers, v.camera, (1.0, 1.0, 1.0), exact=True, delta=d)
                pred = np.clip(o.numpy("rgb"), 0, 1)
                gt = v.rgb * v.alpha + (1 - v.alpha)
                mask = (v.alpha > 0.5).astype(np.float64)
                rows.append({"view": v.name, "psnr": psnr(pred, gt), "ssim": ssim(pred, gt),
                             "psnr_masked": psnr(pred, gt, mask), "ssim_masked": ssim(pred, gt, mask)})
                if out_dir is not None:
                    save_png(Path(out_dir) / f"{v.name}.png", np.concatenate([gt, pred, np.abs(gt - pred) * 4], 1))
        keys = ("psnr", "ssim", "psnr_masked", "ssim_masked")
        mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
        res = {"mean": mean, "views": rows}
        if self.cfg.train_azimuth < 180.0:
            for r, v in zip(rows, self.test):
                r["covered"], r["azimuth"] = self.covered(v), self.azimuth(v)
            for name, want in (("covered", True), ("uncovered", False)):
                sel = [r for r in rows if r["covered"] == want]
                if sel:
                    res[f"mean_{name}"] = {k: float(np.mean([r[k] for r in sel])) for k in keys} | {"views": len(sel)}
        if align:
            from .camera_refine import correction_summary
            res["camera_refine"] = {"train": self.views_fix.summary(),
                                    "test_alignment": correction_summary(np.array(list(deltas.values())))}
        return res


def run_stage1(data_dir, run_dir, cfg: Stage1Config, resume: bool = False, progress: bool = True) -> dict:
    """Train stage 1 with periodic evaluation; writes checkpoint, metrics.json, loss curve, surfel PLYs, report."""
    from dataclasses import asdict

    from ..report import HtmlReport, write_json
    from .trainer import Trainer
    run = Path(run_dir)
    cfg_path = run / "config.json"
    if run.exists() and (run / "checkpoint.npz").is_file() and not resume:
        raise ValueError(f"{run}: holds a run already; use --resume to continue it or choose a new folder")
    stage = Stage1(data_dir, cfg)
    tr = Trainer(stage, cfg, run, progress=progress)
    if resume:
        tr.load()
    write_json(cfg_path, {"stage": "stage1", "data": str(Path(data_dir).resolve()), "config": asdict(cfg)})
    evals = []
    t0 = time.perf_counter()
    while tr.it < cfg.iterations:
        nxt = min(cfg.iterations, (tr.it // cfg.eval_every + 1) * cfg.eval_every)
        tr.train(until=nxt)
        ev = stage.evaluate(tr.params, tr.layers)
        evals.append({"it": tr.it, **ev["mean"]})
    final = stage.evaluate(tr.params, tr.layers, run / "eval")
    tr.write_history()
    cloud = stage.cloud(tr.params, tr.layers)
    cloud.save_ply(run / "surfels_canonical.ply")
    stage.poser.pose_cloud(cloud).save_ply(run / "surfels_posed.ply")
    _plot(run / "loss.png", tr.history, evals)
    from ..body.figures import canonical_figure, grid_posing_error
    grid_err = grid_posing_error(stage.can, stage.obs, stage.poser)
    canonical_figure(stage.can, stage.obs, run / "canonical.png")
    # rays that fill the K-buffer while still transmissive show the background through the subject; when they
    # are common the fit runs away (surfels grow and fade to fill the slots: default at K = 32 fell from 30.6 to
    # 17.5 dB over 600 -> 2,400 iterations, 72 % of hit rays saturated), so the run says so
    tail = tr.history[-max(1, len(tr.history) // 10):]
    saturated = float(np.mean([h.get("saturated", 0.0) for h in tail])) if tail else 0.0
    metrics = {"final": final, "evals": evals, "surfels": int(len(tr.layers)), "seconds": time.perf_counter() - t0,
               "iterations": tr.it, "preset": cfg.preset, "grid_posing_error": grid_err, "guidance": stage.guidance,
               "saturated_fraction": saturated}
    write_json(run / "metrics.json", metrics)
    rep = HtmlReport(f"lgs-mi stage 1: {Path(data_dir).name}")
    m = final["mean"]
    rep.p(f"preset {cfg.preset}, {tr.it} iterations, {len(tr.layers)} surfels; held-out PSNR {m['psnr']:.2f} dB "
          f"(masked {m['psnr_masked']:.2f} dB), SSIM {m['ssim']:.4f} (masked {m['ssim_masked']:.4f})")
    rep.p(f"Guidance (SDS prior): {stage.guidance}" + ("" if stage.guidance != "none" else
                                                       " — no diffusion prior guided this run"))
    if "mean_uncovered" in final:
        mc, mu = final["mean_covered"], final["mean_uncovered"]
        rep.p(f"Training views only within ±{cfg.train_azimuth:g}° of the front: held-out masked PSNR "
              f"{mc['psnr_masked']:.2f} dB in {mc['views']} covered views, {mu['psnr_masked']:.2f} dB in "
              f"{mu['views']} uncovered ones.")
    if saturated > 0.1:
        rep.p(f"WARNING: {100 * saturated:.0f} % of the rays that hit the subject filled the K-buffer (K = {cfg.K}) "
              f"while still transmissive over the last tenth of training; raise K.")
        if progress:
            print(f"warning: {100 * saturated:.0f} % of hit rays saturated K = {cfg.K}; raise K", file=sys.stderr)
    if "camera_refine" in final:
        cr = final["camera_refine"]
        rep.p(f"Camera refinement (estimated cameras): training-view corrections {cr['train']['rotation_deg_median']:.3f}° / "
              f"{cr['train']['translation_mm_median']:.2f} mm (median); held-out views scored after test-time "
              f"alignment ({cfg.camera_refine.align_steps} steps, surfels frozen): "
              f"{cr['test_alignment']['rotation_deg_median']:.3f}° / {cr['test_alignment']['translation_mm_median']:.2f} mm.")
    rep.images([run / "loss.png"], run, ["loss and held-out PSNR"], width=480)
    rep.p(f"Canonical pose (blue, front and side) and the observed pose (grey). Canonical body vertices posed "
          f"through the {cfg.grid_resolution}-voxel skinning grid land {grid_err['mean_mm']:.2f} mm (mean), "
          f"{grid_err['max_mm']:.2f} mm (max) from the observed body mesh.")
    rep.images([run / "canonical.png"], run, ["canonical | observed"], width=880)
    rep.table(["view", "PSNR", "SSIM", "PSNR masked", "SSIM masked"],
              [[r["view"], r["psnr"], r["ssim"], r["psnr_masked"], r["ssim_masked"]] for r in final["views"]])
    rep.images(sorted((run / "eval").glob("*.png")), run, [p.stem + ": GT | render | 4×|error|"
                                                            for p in sorted((run / "eval").glob("*.png"))], width=420)
    rep.write(run / "report.html")
    return metrics


def _plot(path, history, evals):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    it = [h["it"] for h in history]
    ax.plot(it, [h["loss"] for h in history], lw=0.6, color="tab:blue")
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss", color="tab:blue")
    if evals:
        ax2 = ax.twinx()
        ax2.plot([e["it"] for e in evals], [e["psnr_masked"] for e in evals], "o-", color="tab:red")
        ax2.set_ylabel("held-out masked PSNR (dB)", color="tab:red")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
