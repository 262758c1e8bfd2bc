"""Typed stage configurations, presets, YAML loading and ``key=value`` overrides.

Presets change numbers, never code paths (DESIGN §6): ``quick`` runs in minutes on 2 cores, ``default`` in tens of
minutes, ``paper`` uses the official counts (LayerGS stage 1: 10,000 iterations, 300k points; recipe §0/§1.7)
and is meant for a GPU.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ..schema import check, merge, ranged, read_yaml

from ..guidance.config import GuidanceConfig
from .camera_refine import CameraRefineConfig


@dataclass
class LearningRates:
    """3DGS/2DGS rates (recipe §3.4); the position rate is scaled as in 3DGS by ``spatial_lr_scale`` (1.1 × the
    camera rig's radius; docs/training.md) and decayed log-linearly."""
    position_init: float = 1.6e-4
    position_final: float = 1.6e-6
    sh: float = 0.0025
    opacity: float = 0.05
    scaling: float = 0.005
    rotation: float = 0.001


@dataclass
class DensifyConfig:
    """2DGS densification (recipe §3.4, scaled to the iteration count)."""
    start: int = 500
    stop: int = 15000
    interval: int = ranged(100, lo=1)
    grad_threshold: float = 2e-4       # on the mean screen-space gradient, in NDC units (3DGS)
    percent_dense: float = ranged(0.01, hi=1.0)  # clone below / split above this fraction of the scene extent
    min_opacity: float = ranged(0.05, hi=1.0, hi_open=True)
    opacity_reset_interval: int = 3000  # 0: never
    max_surfels: int = ranged(300000, lo=1)


@dataclass
class LossConfig:
    l1: float = 0.8
    dssim: float = 0.2
    distortion: float = 1000.0
    distortion_from: int = 2000
    normal: float = 0.05
    normal_from: int = 3000


@dataclass
class StageConfig:
    """The fields every stage shares: schedule, surfel initialisation, renderer, optimiser, losses, evaluation,
    guidance. Each stage's config adds only its own knobs."""
    preset: str = ranged("default", choices=("quick", "default", "paper"))
    iterations: int = ranged(3000, lo=1)
    surfels: int = ranged(30000, lo=1)
    init_sigma: float = ranged(0.7, lo=0.0, lo_open=True)  # initial σ in units of the mean spacing sqrt(area / surfels)
    init_opacity: float = ranged(0.5, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    resolution_scale: float = ranged(1.0, lo=0.0, hi=1.0, lo_open=True)  # train on images downscaled by this factor (1 = dataset resolution)
    # a training view wider than stride_width pixels is trained on every s-th pixel (s = ceil(width / stride_width),
    # a random offset each step: the dataset's own pixels and rays, the full view's low-pass) for the first
    # stride_until of the iterations, then whole; 0 = always whole (docs/speed.md, "Strided training views")
    stride_width: int = ranged(0, lo=0)
    stride_until: float = ranged(1.0, lo=0.0, hi=1.0)
    K: int = ranged(32, lo=1, hi=1024)
    proxy_margin: float = ranged(0.05, hi=1.0)  # training renders reuse (1 + margin)-sized proxies (lgs_mi.render.proxies; docs/speed.md, "Margin proxies built fast")
    proxy_max_age: int = 20            # ... for at most this many iterations before a rebuild
    background: str = ranged("random", choices=("white", "black", "random"))  # 'white', 'black' or 'random' (per step)
    sh_degree: int = ranged(0, hi=3)
    lr: LearningRates = field(default_factory=LearningRates)
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    eval_every: int = ranged(1000, lo=1)
    eval_views: int = ranged(8, lo=1)
    checkpoint_every: int = ranged(500, lo=1)
    grid_resolution: int = ranged(96, lo=8, hi=1024)
    seed: int = 0
    # training views only from cameras within ±train_azimuth degrees of the subject's front (180 = all); held-out
    # views outside that range are scored apart as 'uncovered' (what guidance must inpaint)
    train_azimuth: float = ranged(180.0, lo=0.0, hi=180.0, lo_open=True)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    camera_refine: CameraRefineConfig = field(default_factory=CameraRefineConfig)


@dataclass
class Stage1Config(StageConfig):
    """Stage 1 (one layer for the whole subject) adds nothing to the shared fields."""


@dataclass
class LayerStageConfig(StageConfig):
    """What stages 2 and 3 share (``stages.layered.LayerStage``): the segmentation term."""
    segmentation: float = 1.0          # L1 of the layer label image against the body / garment / background masks
    # its targets on the anti-aliased silhouette rim: 'coverage' (the view's alpha) or 'labels' (1 on every
    # pixel labelled subject, 0 elsewhere: the recipe); losses.segmentation
    segmentation_targets: str = ranged("coverage", choices=("coverage", "labels"))


@dataclass
class Stage2Config(LayerStageConfig):
    """Stage 2, the inner layer (recipe §1.9): new inner surfels on the canonical body, the coarse garment frozen,
    a frozen dummy body guiding the occluded depth."""
    # 'grey' (the recipe starts from random colours), 'nearest': the colour of the nearest stage-1 surfel the
    # training views saw as body / inner garment, 'skin': that within 3 cm of one, else the nearest skin
    # (base.nearest_colours; docs/decomposition.md compares them)
    init_colour: str = ranged("skin", choices=("grey", "nearest", "skin"))
    skin_shading: str = ranged("normal", choices=("flat", "normal"))  # init_colour='skin''s tone: one colour ('flat'),
                                       # or the seen skin's at the surfel's posed normal (stages/skin_shading.py)
    warm_start: bool = False           # the stage-1 coarse inner surfels join the new ones, trainable (not in the
                                       # recipe: its 15,000 iterations re-learn the seen body from scratch)
    dummy: bool = True                 # dummy-body guidance (the paper's ablation: false)
    # the dummy render traces every dummy_stride-th pixel of the step's view, its offset cycling through all
    # dummy_stride² of them (LayerStage.dummy_view; docs/speed.md, "A strided dummy render"); 1 = every pixel
    dummy_stride: int = ranged(1, lo=1, hi=8)
    dummy_surfels: int = 0             # opaque surfels on the canonical body; 0 = 2 × surfels
    dummy_distortion: float = 30000.0  # weight of the distortion of inner ∪ dummy inside the garment mask
    hidden_coverage: float = 1.0       # mean over the garment mask of (1 − inner weight) in the inner ∪ dummy render:
                                       # the inner layer covers the body where the garment hides it (not in the
                                       # recipe; 0 turns it off)
    fit_background: bool = True        # the photometric term also covers the background pixels
    unseen_colour: str = ranged("prior", choices=("photometric", "prior"))  # 'prior': colours of surfels no view
                                       # sees as inner are left to the init and SDS (Stage2.photometric_cloud)
    unseen_opacity: str = ranged("main", choices=("main", "dummy"))  # 'dummy': their opacities take no gradient
                                       # from the main render, only from the dummy render's terms and SDS (the recipe: 'main')
    body_dilation_px: float = 13.0     # garment dilation cut out of the body mask, in pixels at 1024² (scaled)
    scale_clip: float = 0.02           # per-axis scale ceiling (m) after every step; 0 = none
    under_garment: float = ranged(0.0, lo=0.0, hi=0.05)  # after every step, inner surfels over the voted garment
                                       # mesh lie at least this far (m) under it (Stage2.keep_under; 0 = off, the recipe)


@dataclass
class Stage3Config(LayerStageConfig):
    """Stage 3, the outer layer (recipe §1.10): outer surfels re-sampled on the coarse garment mesh, the inner
    layer frozen, frozen dummy garment surfels, the scale constraint and distance pruning to the garment mesh."""
    init_colour: str = ranged("nearest", choices=("grey", "nearest"))  # as stage 2's, from the coarse garment surfels seen as garment (the garment is
                                       # seen, so its nearest colour is its own)
    warm_start: bool = False           # the stage-1 coarse garment surfels join the new ones, trainable
    fit_background: bool = False       # the photometric term also covers the background pixels
    dummy: bool = True                 # dummy-garment guidance
    dummy_stride: int = ranged(1, lo=1, hi=8)   # as stage 2's (its normal term then at the strided grid's scale)
    dummy_surfels: int = 0             # opaque surfels on the garment mesh; 0 = 2 × surfels
    dummy_distortion: float = 30000.0  # distortion of outer ∪ dummy over the whole image
    dummy_normal: float = 0.008        # normal consistency of the outer ∪ dummy render ...
    dummy_normal_from: int = 2500      # ... after this iteration
    scale_clip: float = 0.01           # the paper's scaling constraint (m); 0 = none
    prune_distance: float = 0.02       # prune outer surfels farther than this from the garment mesh (m) ...
    prune_distance_late: float = 0.03  # ... and this after ``prune_late_from`` of the iterations
    prune_late_from: float = ranged(0.6, hi=1.0)
    prune_every: int = ranged(1200, lo=1)  # distance pruning every this many iterations, after ``prune_from``
    prune_from: int = 2000



# stage4.hold_unseen: the parameters of the unseen inner surfels each setting holds (takes no gradient for)
HOLD_UNSEEN = {"none": (), "colour": ("sh",), "appearance": ("sh", "opacity_logits"),
               "appearance_scale": ("sh", "opacity_logits", "log_scales"),
               "all": ("means", "quats", "log_scales", "opacity_logits", "sh")}


@dataclass
class Stage4Config(LayerStageConfig):
    """Stage 4 (not in LayerGS): the inner and outer layers refined together on the whole image
    (``stages.joint.Stage4``)."""
    enabled: bool = True               # false: the layers are stage 2's inner and stage 3's outer, as the paper's
    # what of the inner surfels that no training view sees as inner (under the garment) takes no gradient: their
    # colour and opacity ('appearance': they move, but keep what stage 2 made them); docs/decomposition.md, "Stage 4"
    hold_unseen: str = ranged("appearance", choices=tuple(HOLD_UNSEEN))
    # after every step, inner surfels under the outer layer less than this under its local depth are moved to this
    # depth under it (m; 0: off); the inner layer poked through the shirt more the longer stage 4 ran
    # (docs/decomposition.md, "The inner layer kept behind the outer one")
    behind_outer: float = ranged(0.003, lo=0.0, hi=0.02)

# SDS views at the embedded prior's 64² with the low-pass (and proxies) of a 128² render: a quarter of the rays, the
# same surfels found; uncovered held-out views 23.99 against 23.77 dB at 128² (docs/speed.md, "SDS views at the
# prior's size"). 'paper' keeps the config's default (128² views, their own low-pass); sized for the embedded prior:
# with guidance.prior=sd, set guidance.cameras.resolution to its input size and lowpass_scale=1 (docs/guidance.md)
SDS_AT_PRIOR_SIZE = dict(resolution=64, lowpass_scale=2.0)
PRESETS = {
    # why each preset is what it is, with the runs that chose it: docs/training.md (Presets)
    # quick evaluates the held-out views once, at the end, in every stage: an evaluation changes nothing the training
    # makes (tests/test_train.py) and the ones between cost time (docs/speed.md, "One held-out evaluation per stage")
    "quick": dict(iterations=900, surfels=8000, K=64, resolution_scale=1.0, eval_every=900, checkpoint_every=300,
                  eval_views=6, lr=dict(sh=0.01), densify=dict(start=0, stop=0),
                  loss=dict(distortion_from=450, normal_from=600), guidance=dict(cameras=SDS_AT_PRIOR_SIZE)),
    "default": dict(iterations=2400, surfels=16000, K=64, lr=dict(sh=0.005), eval_every=600, checkpoint_every=600,
                    densify=dict(start=0, stop=0), loss=dict(distortion_from=1200, normal_from=1600),
                    guidance=dict(cameras=SDS_AT_PRIOR_SIZE)),
    "paper": dict(iterations=10000, surfels=300000, eval_every=2000, checkpoint_every=1000, eval_views=72,
                  densify=dict(start=500, stop=8000, interval=100), loss=dict(distortion_from=2000, normal_from=3000)),
}


# stages 2 and 3: the recipe's schedule (15,000 / 10,200 iterations, 50k inner / 70k outer surfels, SDS 1.5e-5 /
# 8e-6) scaled like stage 1's presets; presets change numbers, never code paths. SDS only in 'paper': with the
# embedded prior it painted stage 2's hidden torso and changed nothing in stage 3 but its time
# (docs/decomposition.md, "No SDS in the quick and default presets"). quick's dummy render traces every other pixel
# (dummy_stride=2: stages 2 / 3 1.39× / 1.47× faster at 256², 1.24× / 1.62× at 128², no score lost; the other presets
# not measured, so whole: docs/speed.md, "A strided dummy render"). quick runs 400 iterations in each, its schedule
# scaled to them (600 until 2026-12-25: at 256² the last third moved the recomposition by 0.05 dB or less on both
# scenes, and cost a sixth of the decomposition's time: docs/decomposition.md, "Stages 2 and 3 at 400 iterations")
STAGE2_PRESETS = {
    "quick": dict(iterations=400, surfels=6000, K=64, eval_every=400, checkpoint_every=300, eval_views=6,
                  lr=dict(sh=0.01), densify=dict(start=0, stop=0), loss=dict(distortion_from=200, normal_from=270),
                  dummy_stride=2, guidance=dict(prior="none", weight=1.5e-5, start=0)),
    "default": dict(iterations=1800, surfels=12000, K=64, lr=dict(sh=0.005), eval_every=600, checkpoint_every=600,
                    densify=dict(start=0, stop=0), loss=dict(distortion_from=900, normal_from=1200),
                    guidance=dict(prior="none", weight=1.5e-5, start=0)),
    "paper": dict(iterations=15000, surfels=50000, dummy_surfels=100000, eval_every=3000, checkpoint_every=1000,
                  eval_views=72, densify=dict(start=300, stop=15000, interval=300, min_opacity=0.005,
                                             percent_dense=0.01, opacity_reset_interval=3000),
                  loss=dict(distortion_from=2000, normal_from=6000), guidance=dict(weight=1.5e-5, start=0)),
}
STAGE3_PRESETS = {
    # quick: 8,000 outer surfels (4,000 until 2026-12-22: the stripes at 256² need twice as many; docs/training.md)
    "quick": dict(iterations=400, surfels=8000, K=64, eval_every=400, checkpoint_every=300, eval_views=6,
                  lr=dict(sh=0.01), densify=dict(start=0, stop=0), loss=dict(distortion_from=200, normal_from=270),
                  dummy_normal_from=170, prune_every=100, prune_from=100, dummy_stride=2,
                  guidance=dict(prior="none", weight=8e-6, start=50)),
    "default": dict(iterations=1800, surfels=8000, K=64, lr=dict(sh=0.005), eval_every=600, checkpoint_every=600,
                    densify=dict(start=0, stop=0), loss=dict(distortion_from=900, normal_from=1200),
                    dummy_normal_from=750, prune_every=300, prune_from=300,
                    guidance=dict(prior="none", weight=8e-6, start=100)),
    "paper": dict(iterations=10200, surfels=70000, dummy_surfels=100000, eval_every=2400, checkpoint_every=1000,
                  eval_views=72, densify=dict(start=300, stop=12000, interval=300, min_opacity=0.005,
                                             percent_dense=0.01, opacity_reset_interval=3600),
                  loss=dict(distortion_from=2000, normal_from=3000), guidance=dict(weight=8e-6, start=300)),
}

# stage 4: quick runs 300 iterations (150 until 2026-12-22: with 8,000 outer surfels and the inner layer kept behind
# the outer one, 300 gained 0.6 dB on both 256² scenes and kept the hidden region), the others a quarter of stage 3's
# (only 'quick' measured: docs/decomposition.md, "Stage 4")
STAGE4_PRESETS = {
    "quick": dict(iterations=300, K=64, eval_every=300, checkpoint_every=300, eval_views=6, lr=dict(sh=0.01),
                  densify=dict(start=0, stop=0), guidance=dict(prior="none")),
    "default": dict(iterations=450, K=64, lr=dict(sh=0.005), eval_every=450, checkpoint_every=450,
                    densify=dict(start=0, stop=0), guidance=dict(prior="none")),
    "paper": dict(iterations=2500, eval_every=2500, checkpoint_every=1000, eval_views=72,
                  densify=dict(start=0, stop=0), guidance=dict(prior="none")),
}


STAGES = {"stage1": (Stage1Config, PRESETS), "stage2": (Stage2Config, STAGE2_PRESETS),
          "stage3": (Stage3Config, STAGE3_PRESETS), "stage4": (Stage4Config, STAGE4_PRESETS)}


def _override_dict(ov: str) -> dict:
    if "=" not in ov:
        raise ValueError(f"override {ov!r}: expected key=value")
    key, val = ov.split("=", 1)
    parts = key.split(".")
    d: dict = {}
    cur = d
    for p in parts[:-1]:
        cur[p] = {}
        cur = cur[p]
    cur[parts[-1]] = val
    return d


def stage_config(stage: str, preset: str = "default", yaml_path=None, overrides=(), named: str = ""):
    """``stage``'s config: its preset, then a YAML file, then ``a.b=value`` overrides (``named``: the prefix the
    user wrote them with, e.g. ``stage2.``, for the error messages)."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; known: {sorted(STAGES)}")
    cls, presets = STAGES[stage]
    if preset not in presets:
        raise ValueError(f"unknown preset {preset!r}; known: {sorted(presets)}")
    cfg = cls(preset=preset)
    merge(cfg, presets[preset], f"preset {preset!r}")
    if yaml_path:
        merge(cfg, read_yaml(yaml_path, "a mapping of stage settings"), str(yaml_path))
    for ov in overrides:
        merge(cfg, _override_dict(ov), f"--set {named}{ov}", text=True)
    check(cfg, stage)
    try:
        cfg.guidance.validate()
    except ValueError as e:
        raise ValueError(f"{stage}: {e}") from None
    return cfg


def stage1_config(preset: str = "default", yaml_path=None, overrides=()) -> Stage1Config:
    """Stage 1's config: preset, then a YAML file, then ``a.b=value`` overrides."""
    return stage_config("stage1", preset, yaml_path, overrides)


RETIRED = {"views_per_step"}     # settings older runs saved that no code reads any more (they did nothing)
# settings added later, with the value runs made before them (whose config.json lacks the key) ran with: resuming
# such a run with today's default is refused by name, and ``--set KEY=VALUE`` continues it as it was
INTRODUCED = {"segmentation_targets": "labels", "skin_shading": "flat", "stage4": {"enabled": False},
              "behind_outer": 0.0, "lowpass_scale": 1.0, "stride_width": 0, "stride_until": 1.0,
              "dummy_stride": 1}


def restore_config(cfg, saved: dict):
    """Copy a saved config (``dataclasses.asdict`` of one, from a run's config.json) back into ``cfg``; retired
    keys (``RETIRED``) are skipped, and a field the saved config lacks takes its ``INTRODUCED`` value."""
    for f in dataclasses.fields(cfg):
        if f.name not in saved and f.name in INTRODUCED:
            setattr(cfg, f.name, INTRODUCED[f.name])
    for k, v in saved.items():
        if k in RETIRED:
            continue
        cur = getattr(cfg, k)
        if dataclasses.is_dataclass(cur):
            restore_config(cur, v)
        elif isinstance(cur, tuple):
            setattr(cfg, k, tuple(v))
        else:
            setattr(cfg, k, v)
    return cfg
