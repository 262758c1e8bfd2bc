"""Stage 1: one layer of surfels for the whole clothed subject, in canonical space, fitted to the training views.

Surfels are sampled by area on the canonical Anny body (recipe §1.7: LayerGS samples its canonical SMPL-X),
oriented along the surface normal, σ = 0.7·sqrt(area / N), opacity 0.5, grey. Each iteration poses them into the
observed pose with the skinning grid and renders one training view. Loss (recipe §3.4, 2DGS):
0.8·L1 + 0.2·(1 − SSIM) on the image composited over the step's background, plus λ_dist·distortion after
``distortion_from`` and λ_normal·normal consistency after ``normal_from``, both summed inside the subject's mask
and divided by the pixel count (2DGS's image mean).
With ``guidance.prior`` set, an :class:`~lgs_mi.guidance.hook.SDSHook` adds the SDS term (recipe §1.6-1.7: renders
of the canonical layer in the canonical or the SDS pose from random SDS cameras, the outer prompt).
"""
from __future__ import annotations

import hashlib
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
        ext = np.ptp(self.obs.vertices, 0)
        self.extent = float(np.linalg.norm(ext)) / 2
        # 3DGS's spatial_lr_scale: 1.1 × the largest distance of a training camera from the cameras' centroid
        cc = np.array([v.camera.center for v in self.train])
        self.spatial_lr_scale = 1.1 * float(np.linalg.norm(cc - cc.mean(0), axis=1).max())
        cam0 = self.train[0].camera
        dist = float(np.linalg.norm(cam0.center - self.obs.vertices.mean(0)))
        self.lowpass_extent = (1 / np.sqrt(2)) * dist / cam0.fx
        self.strategy = DensifyStrategy(cfg.densify, self.extent)
        self._targets: dict = {}
        self.extra_terms = []  # guidance hooks: hook(it, render) -> {name: term}
        self.guidance = "none"
        g = cfg.guidance.validate()
        if g.prior != "none":
            from ..body.canonical import Poser
            from ..guidance.hook import SDSHook, make_prior
            from ..guidance.prior_data import SDS_POSE
            prior = make_prior(g)
            sds_body = bm.instance(ph, SDS_POSE)
            self.sds_poser = Poser(self.grid, self.can.bone_transforms, sds_body.bone_transforms)
            c = g.cameras
            f_min = 0.5 * c.resolution / np.tan(np.radians(max(c.fovy)) / 2)
            self.sds_lowpass_extent = (1 / np.sqrt(2)) * max(c.distance) / f_min
            self.extra_terms.append(SDSHook(g, prior, self.can, sds_body, stage="outer", seed=cfg.seed))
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

    def render(self, params, layers, camera, bg, exact: bool = False):
        """Pose and render; training renders reuse margin proxies, ``exact`` ones (evaluation) never do."""
        from ..render import RenderOptions, render
        posed = self.poser.pose_cloud(self.cloud(params, layers))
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

    def extra_state(self) -> dict:
        return {f"hook{i}": h.state_dict() for i, h in enumerate(self.extra_terms) if hasattr(h, "state_dict")}

    def load_extra_state(self, state: dict) -> None:
        for i, h in enumerate(self.extra_terms):
            if f"hook{i}" in state:
                h.load_state_dict(state[f"hook{i}"])

    def step(self, it, params, layers, view, bg):
        import mitsuba as mi

        from ..losses import depth_distortion, dssim, l1, normal_consistency
        out = self.render(params, layers, view.camera, bg)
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

        from ..metrics import psnr, ssim
        from ..report import save_png
        rows = []
        with dr.suspend_grad():
            for v in self.test:
                o = self.render(params, layers, v.camera, (1.0, 1.0, 1.0), exact=True)
                pred = np.clip(o.numpy("rgb"), 0, 1)
                gt = v.rgb * v.alpha + (1 - v.alpha)
                mask = (v.alpha > 0.5).astype(np.float64)
                rows.append({"view": v.name, "psnr": psnr(pred, gt), "ssim": ssim(pred, gt),
                             "psnr_masked": psnr(pred, gt, mask), "ssim_masked": ssim(pred, gt, mask)})
                if out_dir is not None:
                    save_png(Path(out_dir) / f"{v.name}.png", np.concatenate([gt, pred, np.abs(gt - pred) * 4], 1))
        mean = {k: float(np.mean([r[k] for r in rows])) for k in ("psnr", "ssim", "psnr_masked", "ssim_masked")}
        return {"mean": mean, "views": rows}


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
    metrics = {"final": final, "evals": evals, "surfels": int(len(tr.layers)), "seconds": time.perf_counter() - t0,
               "iterations": tr.it, "preset": cfg.preset, "grid_posing_error": grid_err, "guidance": stage.guidance}
    write_json(run / "metrics.json", metrics)
    rep = HtmlReport(f"lgs-mi stage 1: {Path(data_dir).name}")
    m = final["mean"]
    rep.p(f"preset {cfg.preset}, {tr.it} iterations, {len(tr.layers)} surfels; held-out PSNR {m['psnr']:.2f} dB "
          f"(masked {m['psnr_masked']:.2f} dB), SSIM {m['ssim']:.4f} (masked {m['ssim_masked']:.4f})")
    rep.p(f"Guidance (SDS prior): {stage.guidance}" + ("" if stage.guidance != "none" else
                                                       " — no diffusion prior guided this run"))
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
