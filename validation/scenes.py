"""Randomised scene families for the renderer cross-check. Each returns a :class:`Scene`.

Every scene's camera is rolled about its axis, has fx ≠ fy and an off-centre principal point, and is built twice
from the same numbers: the renderer's ``Camera`` through ``Camera.look_at`` (then roll, fx/fy and offset), the
reference's ``RefCamera`` through ``contract.ref_camera`` (its own maths). Scene geometry is laid out from the
reference camera, so a planted bug in ``lgs_mi`` never moves the surfels. SH degrees 0–3, one to three layer
labels, K saturation, the near plane, large depth distortion and the training render path (margin proxies reused
after the cloud moved) each appear in at least one family.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from lgs_mi.geometry import quats_from_normals
from lgs_mi.render.camera import Camera

from .contract import RefCamera, ref_camera

GROUPS = ("means", "quats", "log_scales", "opacity_logits", "sh")


@dataclass
class Scene:
    name: str
    parts: list            # list of dicts of numpy arrays (one per layer cloud): means, quats, ... , layers
    camera: Camera         # the renderer's camera
    ref_camera: RefCamera  # the same camera, built by the reference's own code
    options: dict = field(default_factory=dict)   # scene choices given to both sides (K, background, ...)
    note: str = ""
    tol: dict = field(default_factory=dict)       # output → factor on its tolerances (see crosscheck.TOL)
    moved: list | None = None   # training path: parts after a small move (render 1 builds margin proxies, render 2
    #                             of ``moved`` reuses them); the reference renders ``moved``


def camera_pair(eye, target, *, width: int, height: int, fov_y_deg: float, roll_deg: float = 0.0,
                fx_over_fy: float = 1.0, principal_offset=(0.0, 0.0)) -> tuple[Camera, RefCamera]:
    """The renderer's and the reference's camera from the same raw numbers."""
    cam = Camera.look_at(eye, target, width=width, height=height, fov_y_deg=fov_y_deg)
    c2w = cam.c2w.copy()
    c, s = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
    x, y = c2w[:3, 0].copy(), c2w[:3, 1].copy()
    c2w[:3, 0], c2w[:3, 1] = c * x + s * y, -s * x + c * y
    cam = Camera(cam.fy * fx_over_fy, cam.fy, cam.cx + principal_offset[0], cam.cy + principal_offset[1],
                 width, height, c2w)
    ref = ref_camera(eye, target, width=width, height=height, fov_y_deg=fov_y_deg, roll_deg=roll_deg,
                     fx_over_fy=fx_over_fy, principal_offset=principal_offset)
    return cam, ref


def _camera(rng, size=(32, 28), dist=2.5, fov=40.0):
    az = rng.uniform(0, 2 * np.pi)
    el = rng.uniform(-0.3, 0.5)
    eye = dist * np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])
    return camera_pair(eye, rng.normal(0, 0.02, 3), width=size[0], height=size[1], fov_y_deg=fov,
                       roll_deg=rng.uniform(-35, 35), fx_over_fy=rng.uniform(0.8, 1.25),
                       principal_offset=rng.uniform(-3, 3, 2))


def _part(rng, means, quats, scales, opac, sh_deg=0, layer=0):
    n = len(means)
    sh = np.zeros((n, (sh_deg + 1) ** 2, 3))
    sh[:, 0] = rng.normal(0, 0.8, (n, 3))
    if sh_deg:
        sh[:, 1:] = rng.normal(0, 0.3, (n, sh.shape[1] - 1, 3))
    return {"means": means, "quats": quats, "log_scales": np.log(scales),
            "opacity_logits": np.log(opac / (1 - opac)), "sh": sh, "layers": np.full(n, layer)}


def _fwd(ref: RefCamera) -> np.ndarray:
    return ref.R[2].copy()


def random_cloud(seed):
    rng = np.random.default_rng(seed)
    cam, ref = _camera(rng)
    n = 64
    p = _part(rng, rng.normal(0, 0.22, (n, 3)), rng.normal(size=(n, 4)), rng.uniform(0.03, 0.1, (n, 2)),
              rng.uniform(0.05, 0.95, n), sh_deg=3)
    return Scene("random_cloud", [p], cam, ref, {"background": (0.1, 0.2, 0.3)}, "random rotations, SH degree 3")


def opaque_stacks(seed):
    rng = np.random.default_rng(seed)
    cam, ref = _camera(rng, dist=1.0)
    fwd = _fwd(ref)
    right, down = ref.R[0], ref.R[1]
    parts = []
    # four stacks of three face-on surfels 4 cm apart in depth: the front one is held at the α clamp (0.99) over
    # several pixels, behind it T·(1 − α) = 5e-4 (kept), then 5e-5 (the walk stops at T_min = 1e-4)
    for k, (a, b) in enumerate(((-0.12, -0.1), (0.1, -0.08), (-0.08, 0.11), (0.13, 0.09))):
        c = a * right + b * down + rng.normal(0, 0.01, 3)
        means = c[None] + (0.011 * k + np.array([0.0, 0.04, 0.08]))[:, None] * fwd[None]  # stacks staggered
        opac = np.array([0.99999, 0.95, 0.9])
        parts.append(_part(rng, means, quats_from_normals(np.repeat(-fwd[None], 3, 0) + rng.normal(0, 0.05, (3, 3)),
                                                           rng),
                           rng.uniform(0.2, 0.3, (3, 2)), opac, sh_deg=0))
    p = {k: np.concatenate([q[k] for q in parts]) for k in parts[0]}
    return Scene("opaque_stacks", [p], cam, ref, {"background": (0.3, 0.3, 0.3)},
                 "face-on stacks at the α clamp whose walk ends at T_min",
                 tol={"distortion": 10.0})   # w₁·w₂ ≈ 0.01 at 4 cm: a tiny distortion, cancelling in float32


def tilted_grazing(seed):
    rng = np.random.default_rng(seed)
    cam, ref = _camera(rng)
    n = 40
    means = rng.normal(0, 0.2, (n, 3))
    view = means - ref.eye
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    theta = np.radians(np.concatenate([rng.uniform(55, 80, n - 12), rng.uniform(80, 89.5, 12)]))
    ortho = np.cross(view, rng.normal(size=(n, 3)))
    ortho /= np.linalg.norm(ortho, axis=1, keepdims=True)
    normals = np.cos(theta)[:, None] * (-view) + np.sin(theta)[:, None] * ortho
    p = _part(rng, means, quats_from_normals(normals, rng), rng.uniform(0.04, 0.14, (n, 2)),
              rng.uniform(0.3, 0.95, n), sh_deg=2)
    # the ray–plane distance ⟨p − o, n⟩/⟨d, n⟩ at up to 89.5° loses about two digits in float32: the distortion's
    # quaternion gradient was 1.2 % off the (float64) finite differences on one machine (AVX-512), under 1 % on others
    return Scene("tilted_grazing", [p], cam, ref, {}, "normals 55-89.5 degrees from the view ray, SH degree 2",
                 tol={"distortion": 2.0})


def dense_overlap(seed):
    rng = np.random.default_rng(seed)
    cam, ref = _camera(rng)
    n = 48
    fwd = _fwd(ref)
    depth = np.linspace(-0.3, 0.3, n) + rng.normal(0, 0.004, n)
    means = depth[:, None] * fwd[None] + rng.normal(0, 0.02, (n, 3))
    normals = -fwd[None] + rng.normal(0, 0.25, (n, 3))
    p = _part(rng, means, quats_from_normals(normals, rng), rng.uniform(0.12, 0.25, (n, 2)),
              rng.uniform(0.08, 0.25, n))
    return Scene("dense_overlap", [p], cam, ref, {"K": 8, "max_steps": 64},
                 "48 stacked translucent surfels, K = 8 (saturates)", tol={"distortion": 5.0})


def subpixel(seed):
    rng = np.random.default_rng(seed)
    cam, ref = _camera(rng)
    n = 80
    # pixel footprint at 2.5 m: 2.5 / fy ≈ 6.4 cm for this 28-px-high camera; scales are 0.1–0.5 px
    p = _part(rng, rng.normal(0, 0.25, (n, 3)), rng.normal(size=(n, 4)), rng.uniform(0.006, 0.03, (n, 2)),
              rng.uniform(0.3, 0.95, n), sh_deg=1)
    return Scene("subpixel", [p], cam, ref, {}, "surfels of 0.1-0.5 px, the low-pass blob and the floor ℓ dominate")


def three_layers(seed):
    rng = np.random.default_rng(seed)
    cam, ref = _camera(rng)
    fwd = _fwd(ref)
    parts = []
    for layer, (n, shift, lo) in enumerate(((24, 0.0, 0.3), (24, -0.15, 0.2), (16, 0.12, 0.5))):
        parts.append(_part(rng, rng.normal(0, 0.17, (n, 3)) + shift * fwd, rng.normal(size=(n, 4)),
                           rng.uniform(0.04, 0.1, (n, 2)), rng.uniform(lo, 0.9, n), sh_deg=2, layer=layer))
    return Scene("three_layers", parts, cam, ref, {"background": (1.0, 1.0, 1.0)}, "three clouds, labels 0/1/2")


def facing_away(seed):
    rng = np.random.default_rng(seed)
    cam, ref = _camera(rng)
    n = 24
    means = rng.normal(0, 0.2, (n, 3))
    means[0] = 0.3 * _fwd(ref)  # in front of the rest, on the optical axis
    normals = rng.normal(size=(n, 3))
    normals[0] = means[0] - ref.eye  # normal points exactly away from the camera
    p = _part(rng, means, quats_from_normals(normals, rng), rng.uniform(0.05, 0.12, (n, 2)),
              rng.uniform(0.3, 0.9, n), sh_deg=1)
    p["log_scales"][0] = np.log([0.15, 0.1])
    return Scene("facing_away", [p], cam, ref, {}, "surfel 0 faces exactly away (dual-sided)")


def distortion_stack(seed):
    rng = np.random.default_rng(seed)
    cam, ref = _camera(rng)
    fwd = _fwd(ref)
    n = 6
    depth = np.linspace(-0.6, 0.6, n) + rng.normal(0, 0.03, n)
    means = depth[:, None] * fwd[None] + rng.normal(0, 0.05, (n, 3))
    p = _part(rng, means, quats_from_normals(-fwd[None] + rng.normal(0, 0.2, (n, 3)), rng),
              rng.uniform(0.25, 0.4, (n, 2)), rng.uniform(0.3, 0.6, n))
    return Scene("distortion_stack", [p], cam, ref, {}, "6 large translucent surfels 0.24 m apart in depth: "
                 "distortion of the order of the depths")


def near_plane(seed):
    rng = np.random.default_rng(seed)
    cam, ref = _camera(rng, dist=0.6, fov=70.0)
    fwd = _fwd(ref)
    n = 40
    # centres from 0.3 m behind the camera to 0.45 m in front: the near plane (0.2 m) cuts through many surfels
    zc = rng.uniform(-0.3, 0.45, n)
    lateral = rng.normal(0, 0.12, (n, 3))
    lateral -= (lateral @ fwd)[:, None] * fwd
    means = ref.eye + zc[:, None] * fwd + lateral
    p = _part(rng, means, rng.normal(size=(n, 4)), rng.uniform(0.03, 0.12, (n, 2)), rng.uniform(0.3, 0.9, n),
              sh_deg=3)
    return Scene("near_plane", [p], cam, ref, {}, "surfels in front of, across and behind the near plane",
                 tol={"distortion": 0.005})


def training_path(seed):
    rng = np.random.default_rng(seed)
    cam, ref = _camera(rng)
    fwd = _fwd(ref)
    n = 40
    means = rng.normal(0, 0.18, (n, 3))
    normals = -fwd[None] + rng.normal(0, 0.3, (n, 3))
    p = _part(rng, means, quats_from_normals(normals, rng), rng.uniform(0.04, 0.1, (n, 2)),
              rng.uniform(0.3, 0.9, n), sh_deg=1)
    # pairs of nearly coincident surfels swap their depth order when the cloud moves
    for i in range(0, 16, 2):
        p["means"][i + 1] = p["means"][i] + 0.004 * fwd + rng.normal(0, 0.003, 3)
    q = {k: v.copy() for k, v in p.items()}
    q["means"] += rng.normal(0, 0.002, (n, 3))
    for i in range(0, 16, 2):
        q["means"][i] += 0.004 * fwd
        q["means"][i + 1] -= 0.004 * fwd
    q["log_scales"] += rng.normal(0, 0.01, (n, 2))
    q["quats"] += rng.normal(0, 0.003, (n, 4))
    return Scene("training_path", [p], cam, ref, {"proxy_margin": 0.3, "proxy_max_age": 20, "K": 64},
                 "margin proxies built on the cloud, reused after it moved (depth order of 8 pairs swaps)", moved=[q],
                 tol={"distortion": 3.0})   # the pairs 4 mm apart: a small distortion, cancelling in float32


FAMILIES = {f.__name__: f for f in (random_cloud, opaque_stacks, tilted_grazing, dense_overlap, subpixel, three_layers, facing_away,
                                    distortion_stack, near_plane, training_path)}
