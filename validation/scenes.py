"""Randomised scene families for the renderer cross-check. Each returns a :class:`Scene`."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lgs_mi.geometry import quats_from_normals
from lgs_mi.render.camera import Camera

GROUPS = ("means", "quats", "log_scales", "opacity_logits", "sh")


@dataclass
class Scene:
    name: str
    parts: list            # list of dicts of numpy arrays (one per layer cloud): means, quats, ... , layers
    camera: Camera
    options: dict = field(default_factory=dict)   # RenderOptions overrides (also passed to the reference)
    note: str = ""


def _camera(rng, size=(32, 28), dist=2.5):
    az = rng.uniform(0, 2 * np.pi)
    el = rng.uniform(-0.3, 0.5)
    eye = dist * np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])
    return Camera.look_at(eye, rng.normal(0, 0.02, 3), width=size[0], height=size[1], fov_y_deg=40)


def _part(rng, means, quats, scales, opac, sh_deg=0, layer=0):
    n = len(means)
    sh = np.zeros((n, (sh_deg + 1) ** 2, 3))
    sh[:, 0] = rng.normal(0, 0.8, (n, 3))
    if sh_deg:
        sh[:, 1:] = rng.normal(0, 0.25, (n, sh.shape[1] - 1, 3))
    return {"means": means, "quats": quats, "log_scales": np.log(scales),
            "opacity_logits": np.log(opac / (1 - opac)), "sh": sh, "layers": np.full(n, layer)}


def random_cloud(seed):
    rng = np.random.default_rng(seed)
    n = 64
    p = _part(rng, rng.normal(0, 0.22, (n, 3)), rng.normal(size=(n, 4)), rng.uniform(0.03, 0.1, (n, 2)),
              rng.uniform(0.05, 0.95, n), sh_deg=1)
    return Scene("random", [p], _camera(rng), {"background": (0.1, 0.2, 0.3)}, "random rotations, SH degree 1")


def tilted_grazing(seed):
    rng = np.random.default_rng(seed)
    cam = _camera(rng)
    n = 40
    means = rng.normal(0, 0.2, (n, 3))
    view = means - cam.center
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    theta = np.radians(np.concatenate([rng.uniform(55, 80, n - 12), rng.uniform(80, 89.5, 12)]))
    ortho = np.cross(view, rng.normal(size=(n, 3)))
    ortho /= np.linalg.norm(ortho, axis=1, keepdims=True)
    normals = np.cos(theta)[:, None] * (-view) + np.sin(theta)[:, None] * ortho
    p = _part(rng, means, quats_from_normals(normals, rng), rng.uniform(0.04, 0.14, (n, 2)),
              rng.uniform(0.3, 0.95, n))
    return Scene("tilted_grazing", [p], cam, {}, "normals 55-89.5 degrees from the view ray")


def dense_overlap(seed):
    rng = np.random.default_rng(seed)
    cam = _camera(rng)
    n = 48
    fwd = cam.forward
    depth = np.linspace(-0.3, 0.3, n) + rng.normal(0, 0.004, n)
    means = depth[:, None] * fwd[None] + rng.normal(0, 0.02, (n, 3))
    normals = -fwd[None] + rng.normal(0, 0.25, (n, 3))
    p = _part(rng, means, quats_from_normals(normals, rng), rng.uniform(0.12, 0.25, (n, 2)),
              rng.uniform(0.08, 0.25, n))
    return Scene("dense_overlap", [p], cam, {"K": 8, "max_steps": 64}, "48 stacked translucent surfels, K = 8 (saturates)")


def subpixel(seed):
    rng = np.random.default_rng(seed)
    cam = _camera(rng)
    n = 80
    # pixel footprint at 2.5 m: 2.5 / fy ≈ 6.4 cm for this 28-px-high camera; scales are 0.1–0.5 px
    p = _part(rng, rng.normal(0, 0.25, (n, 3)), rng.normal(size=(n, 4)), rng.uniform(0.006, 0.03, (n, 2)),
              rng.uniform(0.3, 0.95, n))
    ell = (1 / np.sqrt(2)) * 2.5 / cam.fy
    return Scene("subpixel", [p], cam, {"lowpass_extent": ell}, "surfels of 0.1-0.5 px, low-pass blob dominates")


def two_layers(seed):
    rng = np.random.default_rng(seed)
    cam = _camera(rng)
    inner = _part(rng, rng.normal(0, 0.15, (32, 3)), rng.normal(size=(32, 4)), rng.uniform(0.04, 0.1, (32, 2)),
                  rng.uniform(0.3, 0.95, 32), layer=0)
    outer = _part(rng, rng.normal(0, 0.2, (32, 3)) - 0.15 * cam.forward, rng.normal(size=(32, 4)),
                  rng.uniform(0.04, 0.1, (32, 2)), rng.uniform(0.2, 0.8, 32), layer=1)
    return Scene("two_layers", [inner, outer], cam, {"background": (1.0, 1.0, 1.0)}, "inner + outer cloud, labels")


def facing_away(seed):
    rng = np.random.default_rng(seed)
    cam = _camera(rng)
    n = 24
    means = rng.normal(0, 0.2, (n, 3))
    means[0] = 0.3 * cam.forward  # in front of the rest, on the optical axis
    normals = rng.normal(size=(n, 3))
    normals[0] = means[0] - cam.center  # normal points exactly away from the camera
    p = _part(rng, means, quats_from_normals(normals, rng), rng.uniform(0.05, 0.12, (n, 2)),
              rng.uniform(0.3, 0.9, n))
    p["log_scales"][0] = np.log([0.15, 0.1])
    return Scene("facing_away", [p], cam, {}, "surfel 0 faces exactly away (dual-sided)")


FAMILIES = {f.__name__: f for f in (random_cloud, tilted_grazing, dense_overlap, subpixel, two_layers, facing_away)}
