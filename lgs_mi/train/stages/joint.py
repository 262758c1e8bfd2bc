"""Stage 4: both layers refined together on the whole image (not in LayerGS; ``stage4.enabled=false`` leaves it out).

Stages 2 and 3 each fit one layer on its own pixels beside the other, frozen: the body pixels for the inner layer,
the garment pixels for the outer one. Neither fits the composite as it is seen: where the outer layer is not quite
opaque the inner layer shows through it, and on the silhouette rim each layer was fitted against a partner that
changed after it (docs/decomposition.md, "Where the recomposition's 3 dB go"). This stage trains them as one cloud:

- Trainable: the inner layer of stage 2 (``<stage 2>/inner_canonical.ply``, layer 0) and the outer layer of stage 3
  (``<stage 3>/outer_canonical.ply``, layer 1), inner rows first; no densification, no dummy layer, no SDS.
- Terms: 0.8·L1 + 0.2·D-SSIM of the composite over the whole image (subject and background) and the segmentation
  term of the layer label image against the dataset's labels (``segmentation_targets``), which keeps each layer on
  its own pixels.
- ``hold_unseen``: what of the inner surfels that no training view sees as body or inner garment (under the garment,
  ``seen_as`` at the initial opacity, from stage 2's PLY, so a resumed run holds the same rows) takes no gradient:
  ``'none'``, ``'colour'`` (their SH), ``'appearance'`` (SH and opacity), ``'appearance_scale'`` (and their scales)
  or ``'all'`` (every parameter); ``config.HOLD_UNSEEN``.
- After every step, each layer's scales are clipped as its own stage clipped them (``scale_clip`` read from the
  stage 2 and stage 3 run folders' ``config.json``, so the rule stays where the stage defines it); then, with
  ``behind_outer`` > 0, every inner surfel under the outer layer (offsets and footprints along the voted garment
  mesh of stage 1's ``lgs-mi mesh``: within ``mesh.garment.BEHIND_REACH`` of it and over it, not past its
  boundary) that lies less than ``behind_outer`` under the outer layer's local depth there (the median offset of
  the outer surfels whose footprints lie near its own, as ``SurfaceSamples.keep_behind``'s defaults count them) is
  moved along the mesh normal to ``behind_outer`` under that depth (not the held rows when ``hold_unseen`` holds
  their means). Against the outer layer itself, not the voted mesh: the outer surfels end
  millimetres under that mesh in places, and an inner layer pushed under the mesh still showed in front of them
  (docs/decomposition.md, "The inner layer kept behind the outer one").
"""
from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path

import numpy as np

from ..config import HOLD_UNSEEN
from ..context import SubjectContext
from .base import INNER, INNER_LABELS, OUTER, Stage, clip_log_scales, detach_rows, seen_where_they_are
from .layered import cached_masks, load_garment_mesh


def _stage_file(stage_dir, name: str, needed: str) -> Path:
    p = Path(stage_dir) / name
    if not p.is_file():
        raise ValueError(f"{p}: missing; stage 4 needs {needed}")
    return p


def saved_scale_clip(stage_dir) -> float:
    """The ``scale_clip`` a finished stage ran with (its ``config.json``; 0 = none)."""
    p = _stage_file(stage_dir, "config.json", "the finished stage's config.json")
    cfg = json.loads(p.read_text()).get("config", {})
    if "scale_clip" not in cfg:
        raise ValueError(f"{p}: field 'config.scale_clip' missing")
    return float(cfg["scale_clip"] or 0.0)


def check_config(cfg) -> None:
    """Settings stage 4 would silently ignore are refused (``decompose.prepare`` calls it before stage 1 starts)."""
    if cfg.guidance.validate().prior != "none":
        raise ValueError(f"stage4.guidance.prior={cfg.guidance.prior}: stage 4 has no SDS term; leave it 'none'")
    if cfg.densify.stop > cfg.densify.start:
        raise ValueError(f"stage4.densify.stop={cfg.densify.stop}: stage 4 does not densify (its held rows are the "
                         f"two stages' surfels); leave densify.start = densify.stop = 0")


class Stage4(Stage):
    name = "stage4"

    def __init__(self, data_dir, cfg, stage1_dir, stage2_dir, stage3_dir):
        from ...surfels import SurfelCloud
        check_config(cfg)
        inner_p = _stage_file(stage2_dir, "inner_canonical.ply", "a finished stage 2")
        outer_p = _stage_file(stage3_dir, "outer_canonical.ply", "a finished stage 3")
        self.clips = (saved_scale_clip(stage2_dir), saved_scale_clip(stage3_dir))     # inner, outer
        super().__init__(SubjectContext(data_dir, cfg), cfg)
        self.inner = SurfelCloud.load_ply(inner_p).with_layer(INNER)
        self.outer = SurfelCloud.load_ply(outer_p).with_layer(OUTER)
        self._masks: dict = {}
        self._garment = None    # behind_outer > 0: SurfaceSamples of the voted garment mesh
        if cfg.behind_outer > 0:
            from ...mesh.garment import SurfaceSamples
            self._garment = SurfaceSamples(*load_garment_mesh(stage1_dir, "stage 4's behind_outer"))

    def init_params(self, rng):
        import mitsuba as mi
        a, b = self.inner.to_numpy(), self.outer.to_numpy()     # one SH degree: stage 3 rendered them together
        keys = ("means", "quats", "log_scales", "opacity_logits", "sh")
        params = {k: mi.TensorXf(np.ascontiguousarray(np.concatenate([a[k], b[k]], 0), np.float32)) for k in keys}
        layers = np.concatenate([np.full(len(self.inner), INNER), np.full(len(self.outer), OUTER)]).astype(np.int64)
        self.strategy.reset_stats(len(layers))
        return params, layers

    @cached_property
    def held_rows(self) -> np.ndarray:
        """(N_inner + N_outer,) bool: the inner surfels no training view sees as inner (module docstring)."""
        seen = seen_where_they_are(self.ctx, self.inner, self.cfg.init_opacity, INNER_LABELS)
        return np.concatenate([~seen, np.zeros(len(self.outer), bool)])

    @cached_property
    def _keep(self) -> dict:
        """{parameter: 1 / 0 per row, kept / held, shaped for ``detach_rows``} of the ``hold_unseen`` parameters."""
        import mitsuba as mi
        keep = (~self.held_rows).astype(np.float32)
        n = len(keep)
        shape = {"means": (n, 1), "quats": (n, 1), "log_scales": (n, 1), "opacity_logits": (n,), "sh": (n, 1, 1)}
        return {k: mi.TensorXf(np.ascontiguousarray(keep.reshape(shape[k]))) for k in HOLD_UNSEEN[self.cfg.hold_unseen]}

    @cached_property
    def _log_caps(self):
        """(N, 1) log of each row's scale clip (its layer's stage's ``scale_clip``; inf where none), or None."""
        if not any(self.clips):
            return None
        import mitsuba as mi
        rows = (len(self.inner), len(self.outer))
        caps = np.concatenate([np.full(n, np.log(c) if c > 0 else np.inf) for n, c in zip(rows, self.clips)])
        return mi.TensorXf(np.ascontiguousarray(caps[:, None], np.float32))

    def masks(self, view):
        return cached_masks(self._masks, view, self.cfg.segmentation_targets)

    def trained_cloud(self, params, layers):
        """The cloud the render sees, the ``hold_unseen`` parameters of the held rows detached."""
        mine = self.cloud(params, layers)
        if not HOLD_UNSEEN[self.cfg.hold_unseen] or not self.held_rows.any():
            return mine
        import dataclasses
        return dataclasses.replace(mine, **{k: detach_rows(getattr(mine, k), m) for k, m in self._keep.items()})

    def step(self, it, params, layers, view, bg):
        from ...losses import dssim, l1, segmentation
        ctx, L = self.ctx, self.cfg.loss
        out = ctx.render([self.trained_cloud(params, layers)], view.camera, bg, num_labels=2)
        target = ctx.composite_target(view, bg)
        terms = {"l1": L.l1 * l1(out.rgb, target), "dssim": L.dssim * dssim(out.rgb, target)}
        if self.cfg.segmentation:
            M = self.masks(view)
            terms["segmentation"] = self.cfg.segmentation * segmentation(out.labels, M.body, M.garment,
                                                                         M.background, M.coverage)
        out.stats_small = self.stats_small(out)
        return out, terms

    def after_step(self, it, params, layers, optim):
        """Each layer's scales clipped at its own stage's ``scale_clip``, then the inner layer kept behind the outer
        one (``behind_outer``; module docstring); the rows keep their order: inner, outer."""
        if self._log_caps is not None:
            params = clip_log_scales(params, self._log_caps)
        if self._garment is None:
            return params, layers, {}
        params, moved = self.keep_behind(params)
        return params, layers, {"behind_outer_moved": moved}

    def keep_behind(self, params) -> tuple:
        """(params, how many inner surfels moved) with the inner means ``behind_outer`` under the outer layer's
        local depth; every other row's bits unchanged."""
        import drjit as dr
        import mitsuba as mi
        x = params["means"].numpy()
        n = len(self.inner)
        inner, m = self._garment.keep_behind(x[:n], x[n:], self.cfg.behind_outer)
        if "means" in HOLD_UNSEEN[self.cfg.hold_unseen]:
            m &= ~self.held_rows[:n]        # held in place ('all'): they keep every bit
        if not m.any():
            return params, 0
        x = np.array(x)
        x[:n][m] = inner[m]
        means = mi.TensorXf(np.ascontiguousarray(x, np.float32))
        dr.enable_grad(means)
        return {**params, "means": means}, int(m.sum())

    def layer_clouds(self, params, layers) -> dict:
        """{'inner': ..., 'outer': ...}: the trained cloud split by layer (canonical space)."""
        from ...surfels import SurfelCloud
        c = self.cloud(params, layers).to_numpy()
        lay = np.asarray(layers)
        return {name: SurfelCloud.from_numpy(**{k: v[lay == layer] for k, v in c.items()})
                for name, layer in (("inner", INNER), ("outer", OUTER))}

    def outputs(self, params, layers, run) -> None:
        for name, cloud in self.layer_clouds(params, layers).items():
            cloud.save_ply(run / f"{name}_canonical.ply")
            self.ctx.poser.pose_cloud(cloud).save_ply(run / f"{name}_posed.ply")

    def evaluate(self, params, layers, out_dir=None) -> dict:
        from ..evaluate import evaluate_composite
        return evaluate_composite(self.ctx, self.composite(params, layers), out_dir)

    def extra_metrics(self) -> dict:
        return {"inner_surfels": len(self.inner), "outer_surfels": len(self.outer),
                "held_surfels": int(self.held_rows.sum()) if HOLD_UNSEEN[self.cfg.hold_unseen] else 0,
                "hold_unseen": self.cfg.hold_unseen, "scale_clips": list(self.clips),
                "behind_outer": self.cfg.behind_outer}

    def report(self, rep, final, run, metrics) -> None:
        rep.p(f"Both layers refined together on the whole image: {metrics['inner_surfels']} inner and "
              f"{metrics['outer_surfels']} outer surfels; held inner surfels (unseen as inner, "
              f"{metrics['hold_unseen']}): {metrics['held_surfels']}; scale clips {self.clips[0] or 'none'} / "
              f"{self.clips[1] or 'none'} m.")
