"""Anchors the renderer benchmark measures itself against, in the same process: the bare K-layer ray cast (the
machine's ray-casting limit on the same proxies) and Mitsuba's own ray-traced Gaussians (``ellipsoids`` shape +
``volprim_rf_basic`` integrator, forward and backward) on the same centres, rotations, scales, opacities and
colours, at the same resolution. Not a test.

volprim_rf_basic is the closest thing Mitsuba ships: 3D Gaussians (here flattened to 1/100 of the smaller
in-plane scale, like the 3DGS export), each hit evaluated at its peak along the ray, no K-buffer (hits are taken
in order of entry into the 3σ ellipsoid shells, ``max_depth`` of them), and the backward pass is radiative
backpropagation (a second traversal). It differs from our 2D surfels in the model, not in the work per ray, so
its forward + backward time at equal N and resolution is a fair yardstick for ours.
"""
from __future__ import annotations

import statistics
import time


def _sync():
    import drjit as dr
    dr.sync_thread()
    return time.perf_counter()


def bare_loop(scene, o, d, K, eps):
    """K successive closest-hit casts per ray, each from just past the previous hit; stops at a miss. Returns the
    number of hits."""
    import drjit as dr
    import mitsuba as mi
    R = dr.width(d)
    with dr.suspend_grad():
        def body(t, active, n):
            pi = scene.ray_intersect_preliminary(mi.Ray3f(o + t * d, d), active=active)
            hit = active & pi.is_valid()
            n = n + dr.select(hit, 1, 0)
            return dr.select(hit, t + pi.t + eps, t), hit & (n < K), n
        t, a, n = dr.while_loop((dr.full(mi.Float, 0.2, R), dr.full(mi.Bool, True, R), dr.zeros(mi.UInt32, R)),
                                lambda t, a, n: a, body)
        dr.eval(t, n)
    return int(dr.sum(n)[0])


def bare_cast_ms(cloud, cameras, K: int, lowpass_extent: float, reps: int = 2) -> float:
    """Median milliseconds of :func:`bare_loop` over ``cameras``, on exact proxies (no margin) of ``cloud`` (already
    in the pose the cameras see) with the renderer's support rule and the given low-pass extent."""
    import drjit as dr

    from lgs_mi.render import RenderOptions
    from lgs_mi.render.proxies import ProxyScene, proxy_vertices
    from lgs_mi.render.surfel_math import surfel_frame
    opts = RenderOptions(K=K, lowpass_extent=lowpass_extent)
    times = []
    with dr.suspend_grad():
        for cam in cameras:
            S = surfel_frame(cloud, cam, lowpass_extent, opts, None)
            px = ProxyScene(proxy_vertices(S), len(cloud))
            o, d, _ = cam.rays()
            dr.eval(o, d)
            for i in range(reps + 1):
                t0 = _sync()
                bare_loop(px.scene, o, d, K, opts.advance_eps)
                if i:
                    times.append(1e3 * (_sync() - t0))
    return statistics.median(times)


def volprim_ms(cloud, camera, K: int, reps: int = 3) -> dict:
    """Median forward and backward milliseconds of ``volprim_rf_basic`` (spp 1, ``max_depth`` = K) on the
    surfels of ``cloud`` as flattened 3D Gaussians, seen by ``camera`` (a ``lgs_mi.render.Camera``), with an L1
    loss against grey; gradients to the ellipsoid records, opacities and colours."""
    import drjit as dr
    import mitsuba as mi
    import numpy as np

    from lgs_mi.surfels import SH_C0
    n = len(cloud)
    means = np.asarray(cloud.means.numpy(), np.float32)
    q = np.asarray(cloud.quats.numpy(), np.float64)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    s = np.exp(np.asarray(cloud.log_scales.numpy(), np.float64))
    scales = np.concatenate([s, 0.01 * s.min(1, keepdims=True)], 1).astype(np.float32)
    opac = (1 / (1 + np.exp(-np.asarray(cloud.opacity_logits.numpy(), np.float64)))).astype(np.float32)
    rgb = np.clip(np.asarray(cloud.sh.numpy())[:, 0, :] * SH_C0 + 0.5, 0, 1).astype(np.float32)
    sh = ((rgb - 0.5) / SH_C0).astype(np.float32)
    c2w = camera.c2w @ np.diag([-1.0, -1.0, 1.0, 1.0])      # OpenCV → Mitsuba camera frame
    f = 0.5 * (camera.fx + camera.fy)
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "volprim_rf_basic", "max_depth": int(K), "srgb_primitives": False},
        "sensor": {"type": "perspective", "fov_axis": "y",
                   "fov": float(np.degrees(2 * np.arctan(0.5 * camera.height / f))),
                   "to_world": mi.ScalarTransform4f(c2w.tolist()),
                   "film": {"type": "hdrfilm", "width": camera.width, "height": camera.height,
                            "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                   "sampler": {"type": "independent", "sample_count": 1}},
        "prims": {"type": "ellipsoids", "centers": mi.TensorXf(means), "scales": mi.TensorXf(scales),
                  "quaternions": mi.TensorXf(np.ascontiguousarray(q[:, [1, 2, 3, 0]], np.float32)),
                  "opacities": mi.TensorXf(opac[:, None]), "sh_coeffs": mi.TensorXf(sh)},
    })
    params = mi.traverse(scene)
    keys = [k for k in ("prims.data", "prims.opacities", "prims.sh_coeffs") if k in params]
    for k in keys:
        dr.enable_grad(params[k])
    params.update()
    grey = mi.TensorXf(np.full((camera.height, camera.width, 3), 0.5, np.float32))
    fwd, bwd = [], []
    for i in range(reps + 1):
        t0 = _sync()
        img = mi.render(scene, params, spp=1, seed=i)
        dr.eval(img)
        t1 = _sync()
        dr.backward(dr.mean(dr.abs(img - grey)))
        dr.eval(*[dr.grad(params[k]) for k in keys])
        t2 = _sync()
        for k in keys:
            dr.clear_grad(params[k])
        if i:
            fwd.append(1e3 * (t1 - t0))
            bwd.append(1e3 * (t2 - t1))
    return {"volprim_forward_ms": statistics.median(fwd), "volprim_backward_ms": statistics.median(bwd),
            "volprim_mean_value": float(dr.mean(img.array)[0]), "volprim_max_depth": int(K), "volprim_n": n}
