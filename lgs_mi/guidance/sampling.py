"""Sample grids from the embedded prior (``lgs-mi prior sample``): an Anny body in a pose, ``views`` cameras
around it (front at azimuth 0, distance 1.75 m, fovy 50°, elevation 0°), its OpenPose skeleton per view, the prompt
with each view's direction suffix, and ``per_view`` ancestral samples per view. The grid's first row shows the skeletons
the prior was conditioned on."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def pose_spec(pose: str):
    from .prior_data import SDS_POSE
    return SDS_POSE if pose == "sds" else pose


def body_views(body, views: int, resolution: int):
    from .cameras import orbit_camera, view_direction
    kp = dict(zip(body.keypoint_labels, body.keypoints))
    pelvis = 0.5 * (kp["left_hip"] + kp["right_hip"])
    out = []
    for i in range(views):
        az = -180.0 + 360.0 * (i + 0.5) / views
        az = (az + 180.0) % 360.0 - 180.0
        out.append((orbit_camera(pelvis, 1.75, az, 0.0, 50.0, resolution), view_direction(az)))
    return out


def sample_grid(prompt: str, pose: str, phenotype: str, out, weights=None, views: int = 8, per_view: int = 2,
                scale: float = 3.0, steps: int = 100, seed: int = 0) -> Path:
    from ..body import body_model
    from ..body.keypoints import openpose18
    from ..report import save_png
    from .embedded import load_prior_net, sample, tokenize
    from .hook import skeleton_batch
    net, cfg, _ = load_prior_net(weights)
    unknown = tokenize([prompt], cfg.max_tokens)[1]
    if unknown:
        print(f"  note: words outside the prior's vocabulary are read as <unk>: {unknown}")
    body = body_model().instance(phenotype, pose_spec(pose))
    J = openpose18(body.keypoint_labels, body.keypoints)
    cams = body_views(body, views, cfg.resolution)
    sk = skeleton_batch(J, [c for c, _ in cams], cfg.resolution)
    prompts = [f"{prompt}, {direction} view" for _, direction in cams]
    rows = [np.concatenate(list(sk.permute(0, 2, 3, 1).numpy()), 1)]
    for k in range(per_view):
        x = sample(net, cfg, prompts, sk, steps=steps, scale=scale, seed=seed + k)
        rows.append(np.concatenate(list(x.permute(0, 2, 3, 1).numpy()), 1))
    out = Path(out)
    save_png(out, np.concatenate(rows, 0))
    return out
