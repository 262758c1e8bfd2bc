"""Typed configuration of the diffusion guidance (SDS): the prior, the SDS maths, the SDS cameras, the schedule.

Defaults follow the official LayerGS / GALA code (``docs/sources.md`` §1): classifier-free
guidance 12, t ~ U[0.02, 0.98] with no annealing, w(t) = √ᾱ_t (1 − ᾱ_t), SD input 512², camera distance
[1.5, 2.0], elevation [−30°, 30°], stratified azimuth, fovy [40°, 70°], the back zoom-in (p 0.2, distance
[0.6, 0.8]) and the legs zoom-in (p 0.1), canonical pose with probability 0.5. The stage presets change the
numbers (weight, batch, every, resolution), never the code path.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from ..schema import ranged


@dataclass
class ZoomConfig:
    """A close-up SDS camera: used with probability ``prob`` while ``start <= it < stop``. ``height`` is the
    look-at height above the canonical pelvis, in units of the body's height (0.15 ≈ the chest / upper back,
    −0.25 ≈ the thighs); ``azimuth`` the range it is drawn from (degrees, 0 = front)."""
    prob: float = ranged(0.0, hi=1.0)
    distance: tuple = ranged((0.6, 0.8), lo=0.0, lo_open=True)
    height: float = ranged(0.0, lo=-1.0, hi=1.0)
    azimuth: tuple = ranged((-180.0, 180.0), lo=-360.0, hi=360.0)
    start: int = 0
    stop: int = 1 << 30


@dataclass
class SDSCameraConfig:
    distance: tuple = ranged((1.5, 2.0), lo=0.0, lo_open=True)  # metres from the look-at point (recipe: SMPL-X units, ≈ metres)
    elevation: tuple = ranged((-30.0, 30.0), lo=-90.0, hi=90.0)  # degrees
    fovy: tuple = ranged((40.0, 70.0), lo=1.0, hi=179.0)  # degrees
    resolution: int = ranged(128, lo=16, hi=4096)  # render size of SDS views; the prior resizes (antialiased) to its input.
                                          # 2× the embedded prior's 64², as the recipe renders 1024² for SD's 512²:
                                          # surfels stay near pixel size, so the low-pass proxies stay small
    # the screen-space low-pass (σ = 0.71 px / lowpass_scale) and proxy floor of a render lowpass_scale times this
    # size (1: the view's own): 64² views with 128²'s low-pass (2) cast a quarter of the rays on the same proxies
    # (stage 1's quick and default presets, train/config.SDS_AT_PRIOR_SIZE)
    lowpass_scale: float = ranged(1.0, lo=1.0, hi=16.0)
    uniform_sphere_prob: float = ranged(0.5, hi=1.0)  # share of batches whose elevation is uniform on the sphere (arcsin)
    canonical_prob: float = ranged(0.5, hi=1.0)  # SDS renders in the canonical pose, else in the SDS pose (arms down)
    back: ZoomConfig = field(default_factory=lambda: ZoomConfig(prob=0.2, height=0.15, azimuth=(90.0, 270.0),
                                                                start=1200))
    legs: ZoomConfig = field(default_factory=lambda: ZoomConfig(prob=0.1, height=-0.25))


@dataclass
class GuidanceConfig:
    prior: str = ranged("embedded", choices=("embedded", "sd", "none"))  # 'embedded' (ships with the package; the default), 'sd' (local weights)
                                          # or 'none'
    weight: float = 1e-5                  # w_sds: dL/dx0 = weight · w(t) · (ε̂ − ε)
    batch: int = ranged(1, lo=1)
    start: int = ranged(300, lo=-1)       # SDS active for start < it < stop (recipe: 300 < it < 30000; -1: from 0)
    stop: int = 1 << 30
    every: int = ranged(1, lo=1)  # one SDS step every ``every`` iterations (CPU budgets)
    guidance_scale: float = 12.0
    t_range: tuple = ranged((0.02, 0.98), lo=0.0, hi=1.0, lo_open=True, hi_open=True, increasing=True)
    weighting: str = ranged("sds", choices=("sds", "uniform"))  # 'sds': √ᾱ(1 − ᾱ) (recipe); 'uniform': 1
    prompt: str = ""                      # empty: the stage's default prompt for the subject's gender
    negative_prompt: str = ""
    direction_suffix: bool = True         # append ", front view" / ", side view" / ", back view"
    seed: int = 99                        # the recipe's fixed-seed generator for t and ε
    sd_path: str = ""                     # Stable Diffusion 1.5 folder (diffusers layout); or $LGS_MI_SD_PATH
    controlnet_path: str = ""             # ControlNet-OpenPose folder; or $LGS_MI_CONTROLNET_PATH
    taesd_path: str = ""                  # optional TAESD encoder folder; or $LGS_MI_TAESD_PATH
    sd_resolution: int = ranged(512, lo=64, hi=2048)  # SD input size (recipe: renders resized to 512²)
    embedded_path: str = ""               # embedded prior weights; empty: the package's own
    cameras: SDSCameraConfig = field(default_factory=SDSCameraConfig)

    def active(self, it: int) -> bool:
        return self.prior != "none" and self.weight > 0 and self.start < it < self.stop and it % self.every == 0

    def validate(self) -> "GuidanceConfig":
        """Every field against its type and range (``lgs_mi.schema``; the rules are the fields' own)."""
        from ..schema import check
        return check(self, "guidance")


def default_prompt(stage: str, gender: str) -> tuple:
    """The recipe's prompts (positive, negative) per stage; ``gender`` is 'man' or 'woman'."""
    if stage == "inner":
        return (f"a photo of a {gender} wearing pants and a white tank top",
                "shirt, jacket, belt, hoodie, muscular, close up, cropped, worst quality, low quality, jpeg artifacts, "
                "duplicate, morbid, mutilated, mutation, deformed, blurry, bad anatomy, bad proportions, long neck")
    return f"a photo of a {gender} wearing a shirt", ""
