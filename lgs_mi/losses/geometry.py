"""Geometric regularisers of 2DGS: depth distortion and normal consistency.

``normals_from_depth`` back-projects a depth map (camera z) through the camera (pixel centres at +0.5) and takes
central differences, n ∝ (p[x+1] − p[x−1]) × (p[y+1] − p[y−1]), normalised, turned to face the camera, rotated
to world space, zero on the one-pixel border (2DGS ``depth_to_normal``). ``normal_consistency`` is the 2DGS
term mean(1 − n_rendered · α̂·n_depth) with the rendered normal Σ w n (not normalised) and α̂ the detached
alpha, which weights transparent pixels down (2DGS issue #155).
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ..render.gather import exact_gather
from .image import _masked_mean


def depth_distortion(distortion, mask=None):
    H, W, C = distortion.shape
    return _masked_mean(distortion.array, mask, H, W, C)


def normals_from_depth(depth, camera):
    """(H, W, 3) world-space normals of a (H, W, 1) depth map; zero on the border."""
    H, W, _ = depth.shape
    if (camera.height, camera.width) != (H, W):
        raise ValueError("normals_from_depth: depth size does not match the camera")
    z = depth.array
    op = lambda v: dr.opaque(mi.Float, float(v))  # no per-camera kernel recompilation
    fx, fy, cx, cy = op(camera.fx), op(camera.fy), op(camera.cx), op(camera.cy)
    j = dr.arange(mi.UInt32, H * W)
    px, py = mi.Int32(j % W), mi.Int32(j // W)

    def point(dx, dy):
        xx, yy = px + dx, py + dy
        ok = (xx >= 0) & (xx < W) & (yy >= 0) & (yy < H)
        # the order-free adjoint: each depth pixel is read by four neighbours (render.gather)
        zz, = exact_gather((z,), mi.UInt32(dr.select(ok, yy * W + xx, 0)), ok)
        return mi.Vector3f((mi.Float(xx) + 0.5 - cx) / fx * zz, (mi.Float(yy) + 0.5 - cy) / fy * zz, zz)

    dx = point(1, 0) - point(-1, 0)
    dy = point(0, 1) - point(0, -1)
    n = dr.cross(dx, dy)
    border = (px == 0) | (py == 0) | (px == W - 1) | (py == H - 1)
    ln = dr.norm(n)
    ok = ~border & (ln > 1e-12)
    n = dr.select(ok, n / dr.select(ok, ln, 1.0), 0.0)
    # face the camera: the view ray through the pixel points away from the camera (+z); n · ray < 0
    ray = mi.Vector3f((mi.Float(px) + 0.5 - cx) / fx, (mi.Float(py) + 0.5 - cy) / fy, 1.0)
    n = dr.select(dr.dot(n, ray) > 0, -n, n)
    R = camera.c2w[:3, :3]
    nw = mi.Vector3f(*[op(R[i, 0]) * n.x + op(R[i, 1]) * n.y + op(R[i, 2]) * n.z for i in range(3)])
    return mi.TensorXf(dr.ravel(nw), shape=(H, W, 3))


def normal_consistency(normal, depth, alpha, camera, mask=None):
    """2DGS normal consistency between rendered normals and normals from the rendered depth."""
    H, W, _ = normal.shape
    nd = normals_from_depth(depth, camera).array
    a = dr.detach(alpha.array)
    j = dr.arange(mi.UInt32, H * W)
    g = lambda arr, c: dr.gather(mi.Float, arr, j * 3 + c)
    dot = sum(g(normal.array, c) * g(nd, c) for c in range(3)) * a
    return _masked_mean(1.0 - dot, mask, H, W, 1)
