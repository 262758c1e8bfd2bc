"""What stages 2 and 3 share: one trainable layer fitted beside a frozen partner layer, with a frozen dummy layer
guiding its depth (recipe §1.9-1.10).

Per iteration (``LayerStage.step``):

- the main render: trainable ∪ partner, posed, over the step's background (trainable surfels first, so the
  densification statistics read their rows);
- masked photometric term on the pixels this layer must explain (``fits``: the body for stage 2, the garment
  for stage 3, with the background pixels too where ``fit_background``): 0.8·L1 + 0.2·D-SSIM of the masked
  images, both as image means (recipe: ``mean()`` of masked images, not normalised by the mask area);
- the segmentation term on the label image (``losses.segmentation``);
- distortion and normal consistency of the main render inside the ``fits`` mask after their start iterations (image
  means, as stage 1's);
- the dummy terms (``dummy_terms``, each stage's own) on a second render, trainable ∪ dummy (of every
  ``dummy_stride``-th pixel: ``dummy_view``);
- SDS on what the stage's prompt describes (``sds_clouds``).

Masks per training view from the dataset's labels (1 body, 2 outer garment, 3 inner garment): garment = label 2;
body = subject minus the garment dilated by ``body_dilation_px`` pixels at 1024² (recipe: a 13×13 max-pool,
scaled with the resolution; stage 3 does not dilate); background = label 0. The band between stays free.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from .base import INNER, INNER_LABELS, OUTER, Stage, dummy_cloud, nearest_colours, read_colour_source, sample_on_mesh

LABEL_OUTER = 2          # the dataset's outer-garment label


def load_garment_mesh(stage1_dir, needed_by: str):
    """(vertices, faces) of ``<stage1_dir>/mesh/garment_canonical.ply``, the voted garment mesh."""
    import trimesh
    p = Path(stage1_dir) / "mesh" / "garment_canonical.ply"
    if not p.is_file():
        raise ValueError(f"{p}: missing; {needed_by} needs the garment mesh of 'lgs-mi mesh {stage1_dir}'")
    m = trimesh.load(p, process=False)
    if len(m.faces) == 0:
        raise ValueError(f"{p}: the garment vote kept no face; is there an outer garment (label {LABEL_OUTER}) "
                         "in the masks?")
    return np.asarray(m.vertices), np.asarray(m.faces)


@dataclass
class ViewMasks:
    body: object        # mi.TensorXf (H, W, 1)
    garment: object
    background: object
    body_fraction: float
    garment_fraction: float
    background_fraction: float
    garment_pixels: object  # mi.Bool (H·W): the garment mask as render's ``pixels``
    coverage: object = None  # mi.TensorXf (H, W, 1): the view's alpha, the segmentation targets on the rim


def mask_arrays(labels: np.ndarray, dilation_px_at_1024: float = 0.0, alpha: np.ndarray | None = None) -> tuple:
    """(body, garment, background, coverage) of one label map (H, W) as numpy arrays (module docstring);
    ``alpha`` (H, W, 1): the view's coverage (None: none)."""
    from scipy.ndimage import maximum_filter
    garment = labels == LABEL_OUTER
    subject = labels > 0
    r = int(round(0.5 * (dilation_px_at_1024 - 1) * labels.shape[1] / 1024)) if dilation_px_at_1024 > 1 else 0
    grown = maximum_filter(garment, size=2 * r + 1) if r > 0 else garment
    cov = None if alpha is None else np.asarray(alpha, np.float32).reshape(labels.shape + (1,))
    return subject & ~grown, garment, ~subject, cov


def masks_of(body, garment, background, coverage=None) -> ViewMasks:
    """``ViewMasks`` (Dr.Jit tensors) of ``mask_arrays``' arrays."""
    import mitsuba as mi
    f = lambda m: mi.TensorXf(np.ascontiguousarray(m[..., None], np.float32))
    cov = None if coverage is None else mi.TensorXf(np.ascontiguousarray(coverage, np.float32))
    return ViewMasks(f(body), f(garment), f(background), float(body.mean()), float(garment.mean()),
                     float(background.mean()), mi.Bool(np.ascontiguousarray(garment.ravel())), cov)


def view_masks(labels: np.ndarray, dilation_px_at_1024: float = 0.0, alpha: np.ndarray | None = None) -> ViewMasks:
    """Masks of one label map (H, W) (module docstring); ``alpha`` (H, W, 1): the view's coverage."""
    return masks_of(*mask_arrays(labels, dilation_px_at_1024, alpha))


def cached_masks(cache: dict, view, segmentation_targets: str, dilation_px_at_1024: float = 0.0) -> ViewMasks:
    """``view_masks`` of a training view, kept in ``cache`` by its key; the view's alpha as the coverage targets
    when ``segmentation_targets`` is 'coverage'. A strided view's masks are its source view's at its pixels (the
    garment's dilation is the whole view's, not one rounded at the strided size)."""
    if view.key not in cache:
        cache[view.key] = masks_of(*_mask_arrays(cache, view, segmentation_targets, dilation_px_at_1024))
    return cache[view.key]


def _mask_arrays(cache: dict, view, segmentation_targets: str, dilation_px_at_1024: float) -> tuple:
    """``mask_arrays`` of ``view``; a strided view's are its source's (kept in ``cache``: its other offsets ask for
    them again) at its pixels."""
    if view.source is None:
        alpha = view.alpha if segmentation_targets == "coverage" else None
        return mask_arrays(view.labels, dilation_px_at_1024, alpha)
    k = ("arrays", view.source.key)
    if k not in cache:
        cache[k] = _mask_arrays(cache, view.source, segmentation_targets, dilation_px_at_1024)
    return tuple(None if a is None else view.take(a) for a in cache[k])


class LayerStage(Stage):
    fits = "body"           # which mask the trainable layer's photometric term covers: 'body' or 'garment'
    layer_name = "inner"    # the trained layer ('inner' or 'outer'): its label, SDS prompt and PLY names
    colour_labels = INNER_LABELS  # dataset labels whose seen colours ``init_colour`` copies (and stage 2's seen mask)
    dummy_seed = 2          # the dummy layer's draw: np.random.default_rng([cfg.seed, dummy_seed])
    body_dilation_px = 0.0

    def __init__(self, ctx, cfg, partner, surface, colour_source):
        """``partner``: the frozen other layer (a SurfelCloud loaded from the previous stage, so it takes no
        gradient); ``surface``: (vertices, faces) of the canonical mesh the trainable and the dummy surfels are
        sampled on; ``colour_source``: the stage-1 surfel PLY ``init_colour='nearest'`` reads."""
        super().__init__(ctx, cfg)
        self.partner = partner
        self.surface = surface
        self.colour_source = colour_source
        self.layer = INNER if self.layer_name == "inner" else OUTER
        self.dummy = None       # frozen dummy SurfelCloud, or None (ablation)
        if cfg.dummy:
            n = int(cfg.dummy_surfels or 2 * cfg.surfels)
            self.dummy = dummy_cloud(*surface, n, np.random.default_rng([cfg.seed, self.dummy_seed]), cfg.init_sigma,
                                     cfg.sh_degree)
        self._masks: dict = {}
        if self.dummy is not None:
            from ..data import check_stride
            check_stride(ctx.train, cfg.stride_width, cfg.dummy_stride,
                         f"dummy_stride={cfg.dummy_stride} (stride_width={cfg.stride_width})")
        self.prompt = ctx.caption(self.layer_name)
        if cfg.guidance.validate().prior != "none":
            from ...guidance.hook import make_prior
            self.attach_guidance(make_prior(cfg.guidance), self.layer_name, self.prompt)

    def init_params(self, rng):
        n = int(self.cfg.surfels)
        params = sample_on_mesh(*self.surface, n, rng, self.cfg.init_sigma, self.cfg.init_opacity, self.cfg.sh_degree)
        params = self.source_colours(self.place(params), self.cfg.init_colour)
        if self.cfg.warm_start:
            params = self._with_stage1_surfels(params)
            n = int(params["means"].shape[0])
        self.strategy.reset_stats(n)
        return params, np.full(n, self.layer, np.int64)

    def place(self, params: dict) -> dict:
        """The new surfels where the stage's constraints put them, before they are coloured for where they are
        (stage 2's ``under_garment``); none by default."""
        return params

    def source_colours(self, params: dict, mode: str) -> dict:
        """``nearest_colours`` from ``colour_source``, whose training-view votes are rendered once per stage."""
        if mode == "grey":
            return params
        return nearest_colours(params, self._colour_votes, self.colour_labels, mode, normal_of=self.skin_normals())

    def skin_normals(self):
        """canonical points (N, 3) -> posed unit normals (N, 3), which shade the skin tone of ``init_colour='skin'``
        (stage 2's ``skin_shading``); None: one flat tone."""
        return None

    @cached_property
    def _colour_votes(self):
        """``colour_source``'s ColourSource (None: no file), read at the first use."""
        return read_colour_source(self.ctx, self.colour_source)

    def _with_stage1_surfels(self, params: dict) -> dict:
        """``warm_start``: stage 1's surfels of this layer (``colour_source``) first, then the new ones; their SH
        cut or padded to the stage's degree, their scales clipped as every step clips them."""
        import mitsuba as mi

        from ...surfels import SurfelCloud
        if not self.colour_source.is_file():
            raise ValueError(f"{self.colour_source}: missing; warm_start needs stage 1's {self.layer_name} surfels")
        w = SurfelCloud.load_ply(self.colour_source).to_numpy()
        new = {k: np.asarray(v.numpy()) for k, v in params.items()}
        c = new["sh"].shape[1]
        sh = np.zeros((len(w["means"]), c, 3))
        k = min(c, w["sh"].shape[1])
        sh[:, :k] = w["sh"][:, :k]
        w["sh"] = sh
        if self.cfg.scale_clip:
            w["log_scales"] = np.minimum(w["log_scales"], np.log(self.cfg.scale_clip))
        return {key: mi.TensorXf(np.ascontiguousarray(np.concatenate([w[key], new[key]], 0), np.float32))
                for key in new}

    def masks(self, view) -> ViewMasks:
        return cached_masks(self._masks, view, self.cfg.segmentation_targets, self.body_dilation_px)

    def sds_clouds(self, mine) -> list:
        return [mine]

    def dummy_terms(self, it, mine, view, bg, M: ViewMasks) -> dict:
        return {}

    def dummy_view(self, it: int, view):
        """The view the dummy render traces: every ``dummy_stride``-th pixel of the step's view from the offset of
        step ``it`` (all of them in turn over ``dummy_stride``² steps), or the view itself."""
        s = self.cfg.dummy_stride
        if s <= 1:
            return view
        k = it % (s * s)
        return view.strided(s, k % s, k // s)

    def photometric_cloud(self, it, mine, params, layers):
        """The trainable layer as the main render (photometric, segmentation, distortion terms) sees it."""
        return mine

    def step(self, it, params, layers, view, bg):
        from ...losses import depth_distortion, dssim, l1, normal_consistency, segmentation
        ctx, L = self.ctx, self.cfg.loss
        mine = self.cloud(params, layers)
        out = ctx.render([self.photometric_cloud(it, mine, params, layers), self.partner], view.camera, bg,
                         num_labels=2)
        target = ctx.composite_target(view, bg)
        M = self.masks(view)
        own, frac = (M.body, M.body_fraction) if self.fits == "body" else (M.garment, M.garment_fraction)
        fit, ffrac = own, frac
        if self.cfg.fit_background:
            fit, ffrac = own + M.background, frac + M.background_fraction
        terms = {"l1": (L.l1 * ffrac) * l1(out.rgb, target, fit),
                 "dssim": L.dssim * dssim(out.rgb * fit, target * fit)}
        if self.cfg.segmentation:
            seg = segmentation(out.labels, M.body, M.garment, M.background, M.coverage)
            terms["segmentation"] = self.cfg.segmentation * seg
        if L.distortion and it >= L.distortion_from:
            terms["distortion"] = (L.distortion * frac) * depth_distortion(out.distortion, own)
        if L.normal and it >= L.normal_from:
            terms["normal"] = (L.normal * frac) * normal_consistency(out.normal, out.depth, out.alpha, view.camera,
                                                                      own)
        if self.dummy is not None:
            dv = self.dummy_view(it, view)
            terms.update(self.dummy_terms(it, mine, dv, bg, M if dv is view else self.masks(dv)))
        clouds = self.sds_clouds(mine)
        terms.update(self.sds_terms(it, lambda cam, b, pose: ctx.render(clouds, cam, b, pose=pose)))
        out.stats_small = self.stats_small(out)
        return out, terms

    def outputs(self, params, layers, run) -> None:
        cloud = self.cloud(params, layers)
        cloud.save_ply(run / f"{self.layer_name}_canonical.ply")
        self.ctx.poser.pose_cloud(cloud).save_ply(run / f"{self.layer_name}_posed.ply")
        if self.dummy is not None:      # frozen, so the viewer can show what guided the depth
            self.dummy.save_ply(run / "dummy_canonical.ply")
            self.ctx.poser.pose_cloud(self.dummy).save_ply(run / "dummy_posed.ply")

    def extra_metrics(self) -> dict:
        return {"prompt": self.prompt, "dummy_surfels": 0 if self.dummy is None else len(self.dummy),
                "partner_surfels": len(self.partner)}

    def composite(self, params, layers) -> list:
        return [self.cloud(params, layers), self.partner]

    def evaluate(self, params, layers, out_dir=None) -> dict:
        from ..evaluate import evaluate_composite
        return evaluate_composite(self.ctx, self.composite(params, layers), out_dir)
