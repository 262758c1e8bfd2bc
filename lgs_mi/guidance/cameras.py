"""SDS cameras (recipe §1.6, threestudio's ``RandomCameraIterableDataset`` as LayerGS configures it), in this
project's frame: Z up, the subject facing −Y, azimuth 0 = in front of the subject, counter-clockwise seen from
above (the frame of ``dataset.rig``).

Per batch: distance ~ U[distance], elevation uniform in degrees or, for ``uniform_sphere_prob`` of the batches,
uniform on the sphere (arcsin of a uniform sine); azimuth stratified over the batch (one draw per 360°/B slice),
fovy ~ U[fovy]. Each camera may instead be a close-up (back: upper back from behind; legs: the thighs), drawn in the
order back → legs with their own probabilities, only inside their iteration windows. The look-at point is the
canonical pelvis raised by ``height × body height``. The prompt suffix follows the azimuth: |az| < 45° front,
|az| ≥ 135° back, else side (the recipe's ``get_view_direction`` after its −90° azimuth offset).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..render.camera import Camera
from .config import SDSCameraConfig, ZoomConfig


@dataclass
class SDSView:
    camera: Camera
    azimuth: float          # degrees, 0 = front
    elevation: float
    direction: str          # 'front', 'side' or 'back'
    zoom: str               # '', 'back' or 'legs'


def view_direction(azimuth_deg: float) -> str:
    a = (float(azimuth_deg) + 180.0) % 360.0 - 180.0
    if abs(a) < 45.0:
        return "front"
    if abs(a) >= 135.0:
        return "back"
    return "side"


def orbit_camera(target, distance, azimuth_deg, elevation_deg, fovy_deg, resolution, name="sds",
                 lowpass_scale: float = 1.0) -> Camera:
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    eye = np.asarray(target, np.float64) + distance * np.array(
        [np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])
    cam = Camera.look_at(eye, target, width=resolution, height=resolution, fov_y_deg=fovy_deg, name=name)
    return dataclasses.replace(cam, lowpass_scale=lowpass_scale)


class SDSCameraSampler:
    """``sample(rng, batch, it)`` → list of :class:`SDSView` around a body (pelvis point, height in metres)."""

    def __init__(self, cfg: SDSCameraConfig, pelvis, height: float):
        self.cfg, self.pelvis, self.height = cfg, np.asarray(pelvis, np.float64), float(height)

    def _zoom(self, rng, it) -> tuple:
        for name, z in (("back", self.cfg.back), ("legs", self.cfg.legs)):
            z: ZoomConfig
            if z.prob > 0 and z.start <= it < z.stop and rng.random() < z.prob:
                return name, z
        return "", None

    def sample(self, rng: np.random.Generator, batch: int, it: int = 0) -> list:
        c = self.cfg
        sphere = rng.random() < c.uniform_sphere_prob
        views = []
        for i in range(batch):
            az = -180.0 + 360.0 * (i + rng.random()) / batch
            lo, hi = np.radians(c.elevation)
            if sphere:
                el = float(np.degrees(np.arcsin(rng.uniform(np.sin(lo), np.sin(hi)))))
            else:
                el = float(rng.uniform(*c.elevation))
            fovy = float(rng.uniform(*c.fovy))
            name, z = self._zoom(rng, it)
            target = self.pelvis.copy()
            if z is not None:
                dist = float(rng.uniform(*z.distance))
                az = float(rng.uniform(*z.azimuth))
                target[2] += z.height * self.height
            else:
                dist = float(rng.uniform(*c.distance))
            az = (az + 180.0) % 360.0 - 180.0
            cam = orbit_camera(target, dist, az, el, fovy, c.resolution, name=f"sds_{i}", lowpass_scale=c.lowpass_scale)
            views.append(SDSView(cam, az, el, view_direction(az), name))
        return views
