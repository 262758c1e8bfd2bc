"""Stage 3: the outer layer — the garment, clean on its own (paper Stage 3, recipe §1.10).

- Trainable: ``surfels`` outer surfels re-sampled on the coarse garment mesh
  (``<stage 1>/mesh/garment_canonical.ply``), layer 1, coloured from the nearest coarse-garment surfel
  (``init_colour``).
- Frozen partner: the inner layer of stage 2 (``<stage 2>/inner_canonical.ply``), layer 0.
- Frozen dummy garment (``dummy=true``): ``dummy_surfels`` opaque surfels on the garment mesh, layer 2.
- Terms (``layered``): masked RGB on garment pixels, segmentation, distortion and normal on garment pixels; the
  distortion of outer ∪ dummy over the whole image (``dummy_distortion``, recipe 30000) and, after
  ``dummy_normal_from``, its normal consistency (``dummy_normal``, recipe 0.008); SDS on the composite inner +
  outer with the whole subject's caption (only the outer layer takes the gradient).
- After every step: the paper's scaling constraint, per-axis scales clipped at ``scale_clip`` (0.01 m); every
  ``prune_every`` iterations after ``prune_from``, outer surfels farther than ``prune_distance`` (0.02 m; 0.03 m
  after ``prune_late_from`` of the run) from the garment mesh are pruned.
"""
from __future__ import annotations

from pathlib import Path

from ..context import SubjectContext
from .base import INNER, clip_scales, select_rows
from .layered import LayerStage, load_garment_mesh


class Stage3(LayerStage):
    name = "stage3"
    fits = "garment"
    layer_name = "outer"
    colour_labels = (2,)
    dummy_seed = 3

    def __init__(self, data_dir, cfg, stage1_dir, stage2_dir):
        from ...mesh.garment import SurfaceSamples
        from ...surfels import SurfelCloud
        ctx = SubjectContext(data_dir, cfg)
        inner_p = Path(stage2_dir) / "inner_canonical.ply"
        if not inner_p.is_file():
            raise ValueError(f"{inner_p}: missing; stage 3 needs a finished stage 2")
        gv, gf = load_garment_mesh(stage1_dir, "stage 3")
        super().__init__(ctx, cfg, SurfelCloud.load_ply(inner_p).with_layer(INNER), (gv, gf),
                         Path(stage1_dir) / "mesh" / "garment_surfels.ply")
        self._garment = SurfaceSamples(gv, gf)     # distance to the garment mesh (as LayerGS's garment extraction)

    def sds_clouds(self, mine) -> list:
        return [mine, self.partner]

    def dummy_terms(self, it, mine, view, bg, M) -> dict:
        from ...losses import depth_distortion, normal_consistency
        c = self.cfg
        od = self.ctx.render([mine, self.dummy], view.camera, bg, num_labels=3)
        terms = {"dummy_distortion": c.dummy_distortion * depth_distortion(od.distortion)}
        if c.dummy_normal and it >= c.dummy_normal_from:
            terms["dummy_normal"] = c.dummy_normal * normal_consistency(od.normal, od.depth, od.alpha, view.camera)
        return terms

    def prune_threshold(self, it: int) -> float:
        c = self.cfg
        return c.prune_distance_late if it >= c.prune_late_from * c.iterations else c.prune_distance

    def after_step(self, it, params, layers, optim):
        c = self.cfg
        params = clip_scales(params, c.scale_clip)
        k = it + 1
        if c.prune_distance > 0 and c.prune_every > 0 and k >= c.prune_from and k % c.prune_every == 0:
            keep = self._garment.distance(params["means"].numpy()) <= self.prune_threshold(it)
            if keep.any() and not keep.all():
                return select_rows(params, layers, keep, optim, self.strategy)
        return params, layers, {}

    def report(self, rep, final, run, metrics) -> None:
        rep.p(f"Outer layer over the frozen inner layer ({metrics['partner_surfels']} surfels); dummy garment: "
              f"{metrics['dummy_surfels'] or 'off'} surfels; scale clip {self.cfg.scale_clip or 'none'}; SDS prompt: "
              f"“{self.prompt or 'default'}”.")
