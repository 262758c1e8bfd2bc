"""Stage 2: the inner layer — the body and inner garments, complete where the outer garment hides them (paper
Stage 2, recipe §1.9).

- Trainable: ``surfels`` new inner surfels sampled on the canonical body (as stage 1's), layer 0, coloured from
  the stage-1 surfels the training views saw as inner (``init_colour='skin'``: a seen inner surface continues
  3 cm under the garment, farther in it is the subject's skin tone; the recipe starts from random colours).
  With ``unseen_colour='prior'`` the colours of the surfels no training view sees as inner take no photometric
  gradient (``photometric_cloud``; with ``unseen_opacity='dummy'`` their opacities neither), so they keep that
  colour plus what SDS paints; without SDS, those no view sees where they end take the rule's colour there after
  the last step (``recolour_unseen``). With ``skin_shading='normal'`` (not in the recipe) the skin tone is the
  seen skin's colour at the surfel's posed normal (``skin_shading``): the hidden torso shaded as the arms, neck and
  legs facing the same way are.
- Frozen partner: the coarse garment, the stage-1 surfels within 0.015 m of the voted garment mesh
  (``<stage 1>/mesh/garment_surfels.ply``), layer 1.
- Frozen dummy body (``dummy=true``): ``dummy_surfels`` opaque surfels on the canonical body surface, layer 2.
- Terms (``layered``): masked RGB on body and background pixels (``fit_background``), segmentation, distortion and
  normal on body pixels; the occluded part of the distortion on inner ∪ dummy inside the garment mask,
  ``dummy_distortion``·mean(dist·M_garment) (recipe 30000): dummy surfels sit on the body prior, so inner surfels
  under the garment that float away from it spread the depth and are pulled onto the body; the hidden coverage term
  (``hidden_coverage``, not in the recipe), mean over the garment mask of (1 − l₀) in that render, l₀ the inner
  layer's weight: the cheapest way to lower the distortion, and the segmentation term where the coarse garment is
  not quite opaque, is to make the inner surfels under the garment transparent (measured on male_tshirt_trousers at
  128²: without it the inner layer's TSDF mesh had holes over the whole torso); SDS on the inner layer alone, with
  the inner caption built from the dataset's inner garments (e.g. "a photo of a man wearing navy pants"); the quick
  and default presets turn it off (``guidance.prior=none``): with the embedded prior it lowered the hidden region's
  PSNR by 2.3 dB at guidance scale 3 and by 4.3 dB at 12 (docs/decomposition.md); ``--set stage2.guidance.prior=sd``
  with local Stable Diffusion weights is the recipe.
- After every step: per-axis scale clip at ``scale_clip`` (0.02 m); with ``under_garment`` > 0 (not in the recipe),
  inner surfels over the voted garment mesh (within ``UNDER_REACH`` of it, offset along its normal) that lie less
  than ``under_garment`` under it are moved along the normal to that depth (``keep_under``; also at the start,
  before the new surfels are coloured).
  Under a skin-tight garment it takes the inner surfels poking through the coarse garment back under it; alone it
  does not keep the inner layer whole there (``unseen_opacity`` does; docs/decomposition.md, "Holding the unseen
  inner surfels").
"""
from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np

from ..context import SubjectContext
from .base import INNER_LABELS, OUTER, at_opacity, clip_scales, detach_rows, seen_where_they_are
from .layered import LayerStage, load_garment_mesh

UNDER_REACH = 0.03      # keep_under: surfels within this of the garment mesh ...
UNDER_FOOT = 0.005      # ... whose offset from the nearest sample is along its normal but for this (m)


class Stage2(LayerStage):
    name = "stage2"
    fits = "body"
    layer_name = "inner"
    colour_labels = INNER_LABELS
    dummy_seed = 2

    def __init__(self, data_dir, cfg, stage1_dir):
        from ...surfels import SurfelCloud
        ctx = SubjectContext(data_dir, cfg)
        garment = Path(stage1_dir) / "mesh" / "garment_surfels.ply"
        if not garment.is_file():
            raise ValueError(f"{garment}: missing; stage 2 needs the coarse garment of 'lgs-mi mesh {stage1_dir}'")
        self.body_dilation_px = cfg.body_dilation_px
        self._seen = None       # photometric_cloud's mask: 1 / 0 per surfel seen / unseen as inner, (N, 1, 1)
        self._garment = None    # under_garment > 0: SurfaceSamples of the voted garment mesh
        if cfg.under_garment > 0:
            from ...mesh.garment import SurfaceSamples
            self._garment = SurfaceSamples(*load_garment_mesh(stage1_dir, "stage 2's under_garment"))
        super().__init__(ctx, cfg, SurfelCloud.load_ply(garment).with_layer(OUTER), (ctx.can.vertices, ctx.can.faces),
                         Path(stage1_dir) / "mesh" / "inner_surfels.ply")

    def skin_normals(self):
        return self._body_normal if self.cfg.skin_shading == "normal" else None

    def _body_normal(self, x):
        """The observed (posed) body's vertex normal at the canonical body vertex nearest each point of ``x``."""
        tree, n = self._body_normals
        return n[tree.query(np.asarray(x, np.float64))[1]]

    @cached_property
    def _body_normals(self):
        """(KD-tree of the canonical body's vertices, the observed body's vertex normals), built at the first use."""
        import trimesh
        from scipy.spatial import cKDTree
        obs = self.ctx.obs
        normals = trimesh.Trimesh(obs.vertices, obs.faces, process=False).vertex_normals.copy()
        return cKDTree(self.ctx.can.vertices), normals

    def place(self, params):
        return self.keep_under(params)[0]

    def keep_under(self, params) -> tuple:
        """(params, how many surfels moved) with the means over the garment mesh at least ``under_garment`` under it
        (module docstring); the others' bits unchanged."""
        if self._garment is None:
            return params, 0
        import drjit as dr
        import mitsuba as mi
        depth = self.cfg.under_garment
        moved, m = self._garment.push_under(params["means"].numpy(), depth, max(UNDER_REACH, depth + UNDER_FOOT),
                                            UNDER_FOOT)
        if not m.any():
            return params, 0
        # the unmoved rows went float32 -> float64 -> float32: their bits come back unchanged
        means = mi.TensorXf(np.ascontiguousarray(moved, np.float32))
        dr.enable_grad(means)
        return {**params, "means": means}, int(m.sum())

    def dummy_terms(self, it, mine, view, bg, M) -> dict:
        from ...losses import depth_distortion, hidden_coverage
        c = self.cfg
        # both terms read the garment pixels alone: only those are traced (the same bits there, the same gradients)
        od = self.ctx.render([mine, self.dummy], view.camera, bg, num_labels=3, pixels=M.garment_pixels)
        terms = {"dummy_distortion": (c.dummy_distortion * M.garment_fraction)
                 * depth_distortion(od.distortion, M.garment)}
        if c.hidden_coverage:
            terms["hidden_coverage"] = (c.hidden_coverage * M.garment_fraction) * hidden_coverage(od.labels, M.garment)
        return terms

    def photometric_cloud(self, it, mine, params, layers):
        """The inner surfels that no training view sees as body or inner garment (under the garment) take no
        gradient from the main render in their colours (``unseen_colour='prior'``) and in their opacities
        (``unseen_opacity='dummy'``); the dummy render's terms (and SDS, when a prior is on) still reach them.

        Colours: their photometric gradient leaks in at the garment's edges (measured on the demo scene: about 30×
        weaker than the others' within 3 cm of the garment mesh), and Adam's normalisation turns it into full-rate
        colour steps that painted the torso in patches of trouser and garment colours; so their colour stays the
        initial one plus what SDS paints. Opacities, the same way: through a coarse garment that is not quite opaque
        (the MakeHuman suit's: alpha 0.98 on its pixels on average) the segmentation term's pull on them is weak
        but steady, Adam makes it a full-rate step, and under that skin-tight garment they turned transparent: the
        inner layer lost its legs (docs/decomposition.md, "Holding the unseen inner surfels").

        The mask is computed (at the initial opacity) on the first step and on the step after each densification
        (``densifies_at``: the rows changed just before it), and kept in the checkpoint."""
        c = self.cfg
        if c.unseen_colour != "prior" and c.unseen_opacity != "dummy":
            return mine
        import dataclasses

        import mitsuba as mi
        n = len(layers)
        if self._seen is None or self._seen.shape[0] != n or self.strategy.densifies_at(it):
            seen = self._seen_now(mine)
            self._seen = mi.TensorXf(np.ascontiguousarray(seen.astype(np.float32).reshape(n, 1, 1)))
        held = {}
        if c.unseen_colour == "prior":
            held["sh"] = detach_rows(mine.sh, self._seen)
        if c.unseen_opacity == "dummy":
            held["opacity_logits"] = detach_rows(mine.opacity_logits, mi.TensorXf(self._seen.array, (n,)))
        return dataclasses.replace(mine, **held)

    def _probe(self, mine):
        """``mine`` at the initial opacity (``at_opacity``)."""
        return at_opacity(mine, self.cfg.init_opacity)

    def _seen_now(self, mine) -> np.ndarray:
        """Which surfels of ``mine`` the training views (every third) see as inner where they are now."""
        return seen_where_they_are(self.ctx, mine, self.cfg.init_opacity, self.colour_labels)

    def recolours_at_end(self) -> bool:
        """``unseen_colour='prior'`` with no SDS prior: after the last step the surfels that no training view sees
        as inner where they ended take the ``init_colour`` rule's colour for where they are. The mask of the
        first step went with where they started; some moved under the garment after it and kept colours learnt
        elsewhere or leaked in at the garment's edges (on the demo: hidden PSNR 19.26 -> 20.23 dB,
        docs/decomposition.md). With SDS on, the prior's painting stays."""
        c = self.cfg
        return c.unseen_colour == "prior" and c.init_colour != "grey" and c.guidance.validate().prior == "none"

    def recolour_unseen(self, params, layers) -> dict:
        import mitsuba as mi
        unseen = ~self._seen_now(self.cloud(params, layers))
        if not unseen.any():
            return params
        fresh = self.source_colours(params, self.cfg.init_colour)
        sh = np.asarray(params["sh"].numpy()).copy()
        sh[unseen] = np.asarray(fresh["sh"].numpy())[unseen]
        return {**params, "sh": mi.TensorXf(np.ascontiguousarray(sh, np.float32))}

    def extra_state(self) -> dict:
        state = super().extra_state()
        if self._seen is not None:      # kept, so a resumed run uses the mask the first run computed
            state["seen"] = np.asarray(self._seen.numpy(), np.float32).ravel()
        return state

    def load_extra_state(self, state: dict) -> None:
        super().load_extra_state(state)
        if "seen" in state:
            import mitsuba as mi
            m = np.asarray(state["seen"], np.float32)
            self._seen = mi.TensorXf(np.ascontiguousarray(m.reshape(-1, 1, 1)))

    def extra_metrics(self) -> dict:
        unseen = None if self._seen is None else int((np.asarray(self._seen.numpy()) == 0).sum())
        return {**super().extra_metrics(), "unseen_colour": self.cfg.unseen_colour,
                "unseen_opacity": self.cfg.unseen_opacity, "unseen_surfels": unseen}

    def after_step(self, it, params, layers, optim):
        params = clip_scales(params, self.cfg.scale_clip)
        params, moved = self.keep_under(params)
        if it == self.cfg.iterations - 1 and self.recolours_at_end():
            params = self.recolour_unseen(params, layers)
        return params, layers, ({"under_garment_moved": moved} if self._garment is not None else {})

    def report(self, rep, final, run, metrics) -> None:
        rep.p(f"Inner layer over the frozen coarse garment ({metrics['partner_surfels']} surfels); dummy body: "
              f"{metrics['dummy_surfels'] or 'off'} surfels; SDS prompt: “{self.prompt or 'default'}”.")
