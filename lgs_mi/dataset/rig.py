"""Camera rigs for synthetic datasets: views on a sphere around the subject."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..render.camera import Camera


@dataclass
class RigConfig:
    """72 training views (4 elevations × 18 azimuths, as in the LayerGS setup) and as many test views offset by
    half a step in both angles. ``distance`` None frames the subject's bounding sphere in the field of view."""
    resolution: int = 256
    elevations_deg: tuple = (-15.0, 0.0, 15.0, 30.0)
    azimuths: int = 18
    fov_y_deg: float = 40.0
    distance: float | None = None
    margin: float = 1.08

    def validate(self):
        if int(self.resolution) != self.resolution or not 16 <= self.resolution <= 4096:
            raise ValueError(f"rig.resolution: must be an integer in [16, 4096], got {self.resolution}")
        if self.azimuths < 1 or not self.elevations_deg:
            raise ValueError("rig: need at least one azimuth and one elevation")
        if not 5 <= self.fov_y_deg <= 120:
            raise ValueError("rig.fov_y_deg: must be in [5, 120]")


def rig_from_spec(spec: dict, resolution: int | None = None) -> RigConfig:
    """The camera rig of a scene spec's optional ``render`` block (unknown keys refused), resolution override."""
    r = dict(spec.get("render") or {})
    unknown = sorted(set(r) - {"resolution", "fov_y_deg", "elevations_deg", "azimuths", "distance"})
    if unknown:
        raise ValueError(f"scene render: unknown keys {unknown}")
    if resolution:
        r["resolution"] = resolution
    if "elevations_deg" in r:
        r["elevations_deg"] = tuple(r["elevations_deg"])
    rig = RigConfig(**r)
    rig.validate()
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
