"""The trainer's SDS hook: renders SDS views of the stage's surfels with the Dr.Jit renderer, hands the images to
the prior through ``dr.wrap`` (Dr.Jit → torch), and returns the term ``weight · Σ g·x₀`` whose gradient flows back
into the surfels.

Per active iteration (``GuidanceConfig.active``): ``batch`` cameras from :class:`SDSCameraSampler`, one pose for
the batch (canonical with ``canonical_prob``, else the SDS pose: arms lowered 25°), a random uniform background per
view, the OpenPose skeleton of that pose per camera (face points hidden from behind), the prompt with its direction
suffix. Only the layers in ``layers`` receive the gradient (frozen layers render but are detached by the stage).
The hook's random state is part of the trainer checkpoint, so ``--resume`` repeats the same SDS draws.
"""
from __future__ import annotations

import numpy as np

from ..timing import TIMER
from .cameras import SDSCameraSampler
from .config import GuidanceConfig, default_prompt
from .sds import SDS


def check_prior(cfg: GuidanceConfig) -> None:
    """The weights ``make_prior`` would load are where they should be (paths and folder layouts only, nothing is
    loaded): the decomposition checks every stage's before stage 1 starts, not when stage 2 reaches its prior."""
    if cfg.prior == "embedded":
        from .embedded import weights_file
        weights_file(cfg.embedded_path or None)
    elif cfg.prior == "sd":
        from .sd import resolve_paths
        resolve_paths(cfg.sd_path, cfg.controlnet_path, cfg.taesd_path)


def make_prior(cfg: GuidanceConfig):
    if cfg.prior == "embedded":
        from .embedded import EmbeddedPrior
        return EmbeddedPrior(cfg.embedded_path or None)
    if cfg.prior == "sd":
        import torch

        from .sd import StableDiffusionPrior
        return StableDiffusionPrior(cfg.sd_path, cfg.controlnet_path, cfg.taesd_path, resolution=cfg.sd_resolution,
                                    device="cuda" if torch.cuda.is_available() else "cpu")
    raise ValueError(f"guidance.prior {cfg.prior!r}: no prior to load")


def skeleton_batch(joints, cameras, resolution: int):
    """OpenPose-18 images (B,3,R,R) in [0,1] of world joints seen by ``cameras`` (face points hidden from
    behind)."""
    import torch

    from ..body.keypoints import skeleton_image
    from .prior_data import hide_back_face
    ims = []
    for cam in cameras:
        keep = hide_back_face(joints, cam)
        ims.append(skeleton_image(np.where(keep[:, None], joints, np.nan), cam))
    sk = torch.from_numpy(np.stack(ims)).float().permute(0, 3, 1, 2) / 255
    if sk.shape[-1] != resolution:
        sk = torch.nn.functional.interpolate(sk, size=(resolution, resolution), mode="bilinear",
                                             antialias=sk.shape[-1] > resolution)
    return sk


class SDSHook:
    """``hook(it, render)`` → {'sds': Float} or {}; ``render(camera, background, pose)`` renders the stage's
    surfels ('canonical' or 'sds' pose) and returns a RenderOutput."""

    def __init__(self, cfg: GuidanceConfig, prior, canonical_body, sds_body, stage: str = "outer", seed: int = 0):
        from ..body.keypoints import openpose18
        self.cfg = cfg.validate()
        self.prior = prior
        gender = "woman" if float(canonical_body.phenotype.get("gender", 0)) > 0.5 else "man"
        p, n = default_prompt(stage, gender)
        self.prompt = cfg.prompt or p
        self.negative = cfg.negative_prompt or (n if not cfg.prompt else "")
        self.sds = SDS(prior, cfg.guidance_scale, cfg.t_range, cfg.weighting, cfg.seed, self.negative)
        kp = dict(zip(canonical_body.keypoint_labels, canonical_body.keypoints))
        pelvis = 0.5 * (kp["left_hip"] + kp["right_hip"])
        height = float(np.ptp(canonical_body.vertices[:, 2]))
        self.sampler = SDSCameraSampler(cfg.cameras, pelvis, height)
        self.joints = {"canonical": openpose18(canonical_body.keypoint_labels, canonical_body.keypoints),
                       "sds": openpose18(sds_body.keypoint_labels, sds_body.keypoints)}
        self.rng = np.random.default_rng([seed, 99])
        self.last: dict = {}

    # ---- checkpoint state ----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"rng": self.rng.bit_generator.state, "gen": self.sds.gen.get_state().numpy().tobytes()}

    def load_state_dict(self, s: dict) -> None:
        import torch
        self.rng.bit_generator.state = s["rng"]
        self.sds.gen.set_state(torch.frombuffer(bytearray(s["gen"]), dtype=torch.uint8))

    # ---- the term --------------------------------------------------------------------------------------
    def skeletons(self, views, pose: str):
        return skeleton_batch(self.joints[pose], [v.camera for v in views], self.prior.resolution)

    def __call__(self, it: int, render) -> dict:
        import drjit as dr
        import mitsuba as mi
        if not self.cfg.active(it):
            return {}
        views = self.sampler.sample(self.rng, self.cfg.batch, it)
        pose = "canonical" if self.rng.random() < self.cfg.cameras.canonical_prob else "sds"
        with TIMER.phase("sds: render views"):
            images = [render(v.camera, tuple(float(c) for c in self.rng.random(3)), pose).rgb for v in views]
        with TIMER.phase("sds: skeletons"):
            sk = self.skeletons(views, pose)
        suffix = self.cfg.direction_suffix
        prompts = [f"{self.prompt}, {v.direction} view" if suffix else self.prompt for v in views]
        sds = self.sds

        @dr.wrap(source="drjit", target="torch")
        def term(*imgs):
            import torch
            x = torch.stack(list(imgs)).permute(0, 3, 1, 2).clamp(0, 1)
            loss, step = sds.loss(x, prompts, sk)
            self.last = {"t": step.t.tolist(), "grad_norm": step.grad_norm, "pose": pose,
                         "zoom": [v.zoom for v in views], "directions": [v.direction for v in views]}
            return loss.reshape(1)

        with TIMER.phase("sds: prior (torch)"):
            out = term(*images)
            dr.eval(out)
        return {"sds": self.cfg.weight * mi.Float(out.array)}
