"""Stage 2: the inner layer — the body and inner garments, complete where the outer garment hides them (paper
Stage 2, recipe §1.9).

- Trainable: ``surfels`` new inner surfels sampled on the canonical body (as stage 1's), layer 0, each with the
  colour of the nearest stage-1 surfel outside the garment that training views saw as body or inner garment (``init_colour``; the recipe starts from
  random colours).
- Frozen partner: the coarse garment, the stage-1 surfels within 0.015 m of the voted garment mesh
  (``<stage 1>/mesh/garment_surfels.ply``), layer 1.
- Frozen dummy body (``dummy=true``): ``dummy_surfels`` opaque surfels on the canonical body surface, layer 2.
- Terms (``layered``): masked RGB on body pixels, segmentation, distortion and normal on body pixels; the occluded
  part of the distortion on inner ∪ dummy inside the garment mask, ``dummy_distortion``·mean(dist·M_garment)
  (recipe 30000): dummy surfels sit on the body prior, so inner surfels under the garment that float away from it
  spread the depth and are pulled onto the body; the hidden coverage term (``hidden_coverage``, not in the
  recipe), mean over the garment mask of (1 − l₀) in that render, l₀ the inner layer's weight: the cheapest way to
  lower the distortion, and the segmentation term where the coarse garment is not quite opaque, is to make the
  inner surfels under the garment transparent (measured on male_tshirt_trousers at 128²: without it the inner
  layer's TSDF mesh had holes over the whole torso); SDS on the inner layer alone, with the inner caption built
  from the dataset's inner garments (e.g. "a photo of a man wearing navy pants").
- After every step: per-axis scale clip at ``scale_clip`` (0.02 m).
"""
from __future__ import annotations

from pathlib import Path

from ..context import SubjectContext
from .base import OUTER, clip_scales
from .layered import LayerStage


class Stage2(LayerStage):
    name = "stage2"
    fits = "body"
    layer_name = "inner"
    colour_labels = (1, 3)
    dummy_seed = 2

    def __init__(self, data_dir, cfg, stage1_dir):
        from ...surfels import SurfelCloud
        ctx = SubjectContext(data_dir, cfg)
        garment = Path(stage1_dir) / "mesh" / "garment_surfels.ply"
        if not garment.is_file():
            raise ValueError(f"{garment}: missing; stage 2 needs the coarse garment of 'lgs-mi mesh {stage1_dir}'")
        self.body_dilation_px = cfg.body_dilation_px
        super().__init__(ctx, cfg, SurfelCloud.load_ply(garment).with_layer(OUTER), (ctx.can.vertices, ctx.can.faces),
                         Path(stage1_dir) / "mesh" / "inner_surfels.ply")

    def dummy_terms(self, it, mine, view, bg, M) -> dict:
        from ...losses import depth_distortion, hidden_coverage
        c = self.cfg
        od = self.ctx.render([mine, self.dummy], view.camera, bg, num_labels=3)
        terms = {"dummy_distortion": (c.dummy_distortion * M.garment_fraction)
                 * depth_distortion(od.distortion, M.garment)}
        if c.hidden_coverage:
            terms["hidden_coverage"] = (c.hidden_coverage * M.garment_fraction) * hidden_coverage(od.labels, M.garment)
        return terms

    def after_step(self, it, params, layers, optim):
        return clip_scales(params, self.cfg.scale_clip), layers, {}

    def report(self, rep, final, run, metrics) -> None:
        rep.p(f"Inner layer over the frozen coarse garment ({metrics['partner_surfels']} surfels); dummy body: "
              f"{metrics['dummy_surfels'] or 'off'} surfels; SDS prompt: “{self.prompt or 'default'}”.")
