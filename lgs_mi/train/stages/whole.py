"""Stage 1: one layer of surfels for the whole clothed subject, in canonical space, fitted to the training views.

Surfels are sampled by area on the canonical Anny body (recipe §1.7: LayerGS samples its canonical SMPL-X),
oriented along the surface normal, σ = 0.7·sqrt(area / N), opacity 0.5, grey. Each iteration poses them into the
observed pose with the skinning grid and renders one training view. Loss (recipe §3.4, 2DGS):
0.8·L1 + 0.2·(1 − SSIM) on the image composited over the step's background, plus λ_dist·distortion after
``distortion_from`` and λ_normal·normal consistency after ``normal_from``, both summed inside the subject's mask
and divided by the pixel count (2DGS's image mean).
Unless ``guidance.prior=none`` (the default is the embedded prior), an :class:`~lgs_mi.guidance.hook.SDSHook` adds
the SDS term (recipe §1.6-1.7: renders of the canonical layer in the canonical or the SDS pose from random SDS
cameras, the outer prompt). Estimated cameras (capture datasets) get per-view corrections (``camera_refine``) and
held-out views are scored after test-time alignment.
"""
from __future__ import annotations

import numpy as np

from ..context import SubjectContext
from .base import Stage, sample_on_mesh


class Stage1(Stage):
    name = "stage1"

    def __init__(self, data_dir, cfg):
        super().__init__(SubjectContext(data_dir, cfg), cfg)
        ctx = self.ctx
        self.views_fix = None          # per-view camera corrections (estimated cameras)
        if cfg.camera_refine.active(ctx.kind):
            from ..camera_refine import ViewCorrections
            self.views_fix = ViewCorrections([v.name for v in ctx.train], ctx.scene_centre, cfg.camera_refine,
                                             cfg.iterations)
        self.test_fix: dict = {}       # test-time alignment of held-out views (warm-started between evaluations)
        if cfg.guidance.validate().prior != "none":
            from ...guidance.hook import make_prior
            self.attach_guidance(make_prior(cfg.guidance))

    def attach_guidance(self, prior, prompt_stage: str = "outer", prompt: str = "") -> None:
        super().attach_guidance(prior, prompt_stage, prompt)

    def init_params(self, rng):
        n = int(self.cfg.surfels)
        params = sample_on_mesh(self.ctx.can.vertices, self.ctx.can.faces, n, rng, self.cfg.init_sigma,
                                self.cfg.init_opacity, self.cfg.sh_degree)
        self.strategy.reset_stats(n)
        return params, np.zeros(n, np.int64)

    def render(self, params, layers, camera, bg, exact: bool = False, delta=None):
        return self.ctx.render(self.cloud(params, layers), camera, bg, exact=exact, delta=delta)

    def after_backward(self, it: int) -> None:
        if self.views_fix is not None:
            self.views_fix.step(it)

    def extra_state(self) -> dict:
        s = super().extra_state()
        if self.views_fix is not None:
            s["views_fix"] = self.views_fix.state_dict()
        s["test_fix"] = {k: v.tolist() for k, v in self.test_fix.items()}
        return s

    def load_extra_state(self, state: dict) -> None:
        super().load_extra_state(state)
        if self.views_fix is not None and "views_fix" in state:
            self.views_fix.load_state_dict(state["views_fix"])
        self.test_fix = {k: np.asarray(v) for k, v in state.get("test_fix", {}).items()}

    def align_test_view(self, params, layers, v) -> np.ndarray:
        """Test-time alignment: δ of a held-out view fitted to its image (L1 over white), surfels frozen."""
        import drjit as dr
        import mitsuba as mi

        from ...losses import l1
        from ..optim import adam_numpy
        c = self.cfg.camera_refine
        frozen = {k: mi.TensorXf(dr.detach(t)) for k, t in params.items()}
        d = np.array(self.test_fix.get(v.name, np.zeros(6)), np.float64)
        m, s2 = np.zeros(6), np.zeros(6)
        lr = np.array([c.align_lr_rotation] * 3 + [c.align_lr_translation] * 3)
        rgb_t, a_t = self.ctx.target(v)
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
        from ...losses import depth_distortion, dssim, l1, normal_consistency
        delta = self.views_fix.variable(view.name) if self.views_fix is not None else None
        out = self.render(params, layers, view.camera, bg, delta=delta)
        _, a_t = self.ctx.target(view)
        target = self.ctx.composite_target(view, bg)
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
        cloud = self.cloud(params, layers)
        terms.update(self.sds_terms(it, lambda cam, bg, pose: self.ctx.render(cloud, cam, bg, pose=pose)))
        out.stats_small = self.stats_small(out)
        return out, terms

    def evaluate(self, params, layers, out_dir=None) -> dict:
        from ..evaluate import evaluate_composite
        keys = ("psnr", "ssim", "psnr_masked", "ssim_masked")
        align = self.views_fix is not None
        deltas = {v.name: self.align_test_view(params, layers, v) for v in self.test} if align else None
        res = evaluate_composite(self.ctx, self.composite(params, layers), out_dir, deltas)
        rows = res["views"]
        if self.cfg.train_azimuth < 180.0:
            for r, v in zip(rows, self.test):
                r["covered"], r["azimuth"] = self.ctx.covered(v), self.ctx.azimuth(v)
            for name, want in (("covered", True), ("uncovered", False)):
                sel = [r for r in rows if r["covered"] == want]
                if sel:
                    res[f"mean_{name}"] = {k: float(np.mean([r[k] for r in sel])) for k in keys} | {"views": len(sel)}
        if align:
            from ..camera_refine import correction_summary
            res["camera_refine"] = {"train": self.views_fix.summary(),
                                    "test_alignment": correction_summary(np.array(list(deltas.values())))}
        return res

    def outputs(self, params, layers, run) -> None:
        cloud = self.cloud(params, layers)
        cloud.save_ply(run / "surfels_canonical.ply")
        self.ctx.poser.pose_cloud(cloud).save_ply(run / "surfels_posed.ply")

    def extra_metrics(self) -> dict:
        from ...body.figures import grid_posing_error
        self._grid_err = grid_posing_error(self.ctx.can, self.ctx.obs, self.ctx.poser)
        return {"grid_posing_error": self._grid_err}

    def report(self, rep, final, run, metrics) -> None:
        from ...body.figures import canonical_figure
        cfg = self.cfg
        if "mean_uncovered" in final:
            mc, mu = final["mean_covered"], final["mean_uncovered"]
            rep.p(f"Training views only within ±{cfg.train_azimuth:g}° of the front: held-out masked PSNR "
                  f"{mc['psnr_masked']:.2f} dB in {mc['views']} covered views, {mu['psnr_masked']:.2f} dB in "
                  f"{mu['views']} uncovered ones.")
        if "camera_refine" in final:
            cr = final["camera_refine"]
            rep.p(f"Camera refinement (estimated cameras): training-view corrections "
                  f"{cr['train']['rotation_deg_median']:.3f}° / {cr['train']['translation_mm_median']:.2f} mm "
                  f"(median); held-out views scored after test-time alignment ({cfg.camera_refine.align_steps} "
                  f"steps, surfels frozen): {cr['test_alignment']['rotation_deg_median']:.3f}° / "
                  f"{cr['test_alignment']['translation_mm_median']:.2f} mm.")
        grid_err = metrics["grid_posing_error"]
        canonical_figure(self.ctx.can, self.ctx.obs, run / "canonical.png")
        rep.p(f"Canonical pose (blue, front and side) and the observed pose (grey). Canonical body vertices posed "
              f"through the {cfg.grid_resolution}-voxel skinning grid land {grid_err['mean_mm']:.2f} mm (mean), "
              f"{grid_err['max_mm']:.2f} mm (max) from the observed body mesh.")
        rep.images([run / "canonical.png"], run, ["canonical | observed"], width=880)


def run_stage1(data_dir, run_dir, cfg, resume: bool = False, progress: bool = True) -> dict:
    """Train stage 1 with periodic evaluation; writes checkpoint, metrics.json, loss curve, surfel PLYs, report."""
    from pathlib import Path

    from ..run import guard_run_dir, run_stage
    guard_run_dir(Path(run_dir), resume)
    return run_stage(Stage1(data_dir, cfg), cfg, run_dir, data_dir, resume, progress,
                     title=f"lgs-mi stage 1: {Path(data_dir).name}")
