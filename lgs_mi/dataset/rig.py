"""Camera rigs for synthetic datasets: views on a sphere around the subject."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..render.camera import Camera
from ..schema import check, merge, ranged


@dataclass
class RigConfig:
    """72 training views (4 elevations × 18 azimuths, as in the LayerGS setup) and as many test views offset by
    half a step in both angles. ``distance`` None frames the subject's bounding sphere in the field of view."""
    resolution: int = ranged(256, lo=16, hi=4096)
    elevations_deg: tuple = ranged((-15.0, 0.0, 15.0, 30.0), lo=-89.0, hi=89.0, length=None)
    azimuths: int = ranged(18, lo=1, hi=360)
    fov_y_deg: float = ranged(40.0, lo=5.0, hi=120.0)
    distance: float | None = ranged(None, lo=0.0, lo_open=True)
    margin: float = ranged(1.08, lo=1.0, hi=3.0)

    def validate(self, where: str = "rig"):
        check(self, where)


def rig_from_spec(spec: dict, resolution: int | None = None, where: str = "scene spec") -> RigConfig:
    """The camera rig of a scene spec's optional ``render`` block (typed, unknown keys refused), resolution
    override."""
    r = spec.get("render") or {}
    rig = merge(RigConfig(), r, where, prefix="render.")
    if resolution:
        merge(rig, {"resolution": resolution}, "--res")
    return rig


def framing(vertex_arrays) -> tuple:
    """(centre, radius) that frame a set of meshes (their (V,3) vertex arrays) from every azimuth: the bounding
    box's centre and half of the larger of its height and its horizontal diagonal."""
    allv = np.concatenate(list(vertex_arrays))
    lo, hi = allv.min(0), allv.max(0)
    ext = hi - lo
    return 0.5 * (lo + hi), 0.5 * float(max(ext[2], np.hypot(ext[0], ext[1])))


def sphere_views(center, radius, cfg: RigConfig, split: str) -> list:
    cfg.validate()
    els = np.array(cfg.elevations_deg, dtype=np.float64)
    step_az = 360.0 / cfg.azimuths
    if split == "test":
        step_el = np.diff(els).mean() if len(els) > 1 else 10.0
        els = els + 0.5 * step_el
        az0 = 0.5 * step_az
    elif split == "train":
        az0 = 0.0
    else:
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    dist = cfg.distance or cfg.margin * radius / np.sin(np.radians(cfg.fov_y_deg) / 2)
    cams = []
    for e in els:
        for a in range(cfg.azimuths):
            az = np.radians(az0 + a * step_az)
            el = np.radians(e)
            # azimuth 0 looks at the subject's front (it faces −Y)
            eye = center + dist * np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])
            cams.append(Camera.look_at(eye, center, width=cfg.resolution, height=cfg.resolution,
                                       fov_y_deg=cfg.fov_y_deg, name=f"{split}_{len(cams):03d}"))
    return cams
