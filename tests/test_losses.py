"""Losses: Dr.Jit against independent torch references (values, autograd in float64) and finite differences."""
import math

import numpy as np
import pytest
import torch

import drjit as dr
import mitsuba as mi

from lgs_mi.losses import dssim, l1, normal_consistency, normals_from_depth, ssim_map
from lgs_mi.render import Camera


def _torch_ssim_map(x, y):
    """SSIM map the 3DGS way: conv2d with an 11×11 Gaussian (σ 1.5), zero padding, per channel."""
    g = torch.tensor([math.exp(-((i - 5) ** 2) / (2 * 1.5 ** 2)) for i in range(11)], dtype=x.dtype)
    g = g / g.sum()
    win = (g[:, None] * g[None, :])[None, None].repeat(x.shape[0], 1, 1, 1)
    conv = lambda a: torch.nn.functional.conv2d(a[None], win, padding=5, groups=x.shape[0])[0]
    mx, my = conv(x), conv(y)
    sxx, syy, sxy = conv(x * x) - mx ** 2, conv(y * y) - my ** 2, conv(x * y) - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx ** 2 + my ** 2 + c1) * (sxx + syy + c2))


def _img(rng, h=24, w=20, c=3):
    return rng.random((h, w, c))


def test_ssim_matches_torch_and_gradients_match():
    rng = np.random.default_rng(0)
    a, b = _img(rng), _img(rng)
    b = 0.6 * a + 0.4 * b  # correlated, like a rendering and its target
    ta = torch.tensor(a.transpose(2, 0, 1), requires_grad=True)
    tb = torch.tensor(b.transpose(2, 0, 1))
    ref = _torch_ssim_map(ta, tb)
    A, B = mi.TensorXf(a.astype(np.float32)), mi.TensorXf(b.astype(np.float32))
    dr.enable_grad(A)
    m = np.asarray(ssim_map(A, B)).reshape(a.shape)
    np.testing.assert_allclose(m, ref.detach().numpy().transpose(1, 2, 0), atol=2e-5)
    mask = (rng.random((24, 20, 1)) > 0.3).astype(np.float64)
    loss = dssim(A, B, mi.TensorXf(mask.astype(np.float32)))
    dr.backward(loss)
    tm = torch.tensor(mask.transpose(2, 0, 1)).expand(3, -1, -1)
    tl = 1 - (ref * tm).sum() / tm.sum()
    tl.backward()
    assert abs(float(loss[0]) - float(tl.detach())) < 1e-5
    g = np.asarray(dr.grad(A).numpy())
    gt = ta.grad.numpy().transpose(1, 2, 0)
    assert np.linalg.norm(g - gt) / np.linalg.norm(gt) < 1e-4
    # the reference against central differences (float64)
    f = lambda arr: float(1 - (_torch_ssim_map(torch.tensor(arr.transpose(2, 0, 1)), tb) * tm).sum() / tm.sum())
    for (i, j, c) in [(0, 0, 0), (10, 7, 1), (23, 19, 2), (5, 12, 0)]:
        e = np.zeros_like(a)
        e[i, j, c] = 1e-6
        fd = (f(a + e) - f(a - e)) / 2e-6
        assert abs(fd - gt[i, j, c]) < 1e-6 + 1e-5 * abs(gt[i, j, c])
    assert float(dssim(B, B)[0]) < 1e-6


def test_dssim_gradient_in_both_images_without_mask():
    """The analytic backward pass of ``dssim`` in the target too (layered stages differentiate both), no mask,
    odd sizes: against torch autograd."""
    rng = np.random.default_rng(3)
    a, b = _img(rng, 17, 13), _img(rng, 17, 13)
    b = 0.5 * a + 0.5 * b
    ta, tb = (torch.tensor(v.transpose(2, 0, 1), requires_grad=True) for v in (a, b))
    tl = 1 - _torch_ssim_map(ta, tb).mean()
    tl.backward()
    A, B = mi.TensorXf(a.astype(np.float32)), mi.TensorXf(b.astype(np.float32))
    dr.enable_grad(A, B)
    loss = dssim(A * 1.0, B * 1.0)
    dr.backward(loss)
    assert abs(float(loss[0]) - float(tl.detach())) < 1e-5
    for X, t in ((A, ta), (B, tb)):
        g, gt = np.asarray(dr.grad(X).numpy()), t.grad.numpy().transpose(1, 2, 0)
        assert np.linalg.norm(g - gt) / np.linalg.norm(gt) < 1e-4


def test_l1_masked_and_shape_errors():
    rng = np.random.default_rng(1)
    a, b = _img(rng), _img(rng)
    mask = np.zeros((24, 20, 1))
    mask[:5] = 1
    v = float(l1(mi.TensorXf(a.astype(np.float32)), mi.TensorXf(b.astype(np.float32)),
                 mi.TensorXf(mask.astype(np.float32)))[0])
    assert abs(v - np.abs(a - b)[:5].mean()) < 1e-6
    with pytest.raises(ValueError, match="shapes differ"):
        l1(mi.TensorXf(a.astype(np.float32)), mi.TensorXf(b[:, :10].astype(np.float32)))
    with pytest.raises(ValueError, match="mask must have shape"):
        l1(mi.TensorXf(a.astype(np.float32)), mi.TensorXf(b.astype(np.float32)), mi.TensorXf(mask[:, :3].astype(np.float32)))


def _plane_depth(cam, n_world, p0):
    """Camera z of the plane (x − p0)·n = 0 at each pixel centre."""
    d = cam.ray_directions_numpy()
    t = ((p0 - cam.center) @ n_world) / (d @ n_world)
    return (t * (d @ cam.forward)).reshape(cam.height, cam.width, 1)


def test_normals_from_depth_of_a_plane():
    cam = Camera.look_at([0.3, -2.0, 0.4], [0, 0, 0], width=32, height=24, fov_y_deg=40)
    n = np.array([0.2, -0.9, 0.3])
    n /= np.linalg.norm(n)
    z = _plane_depth(cam, n, np.zeros(3))
    out = normals_from_depth(mi.TensorXf(z.astype(np.float32)), cam).numpy()
    inner = out[1:-1, 1:-1].reshape(-1, 3)
    np.testing.assert_allclose(inner, np.broadcast_to(n, inner.shape), atol=2e-3)  # facing the camera
    assert np.abs(out[0]).max() == 0 and np.abs(out[:, -1]).max() == 0


def test_normal_consistency_gradient_matches_finite_differences():
    cam = Camera.look_at([0.0, -2.0, 0.2], [0, 0, 0], width=12, height=10, fov_y_deg=40)
    rng = np.random.default_rng(3)
    z = _plane_depth(cam, np.array([0, -1.0, 0]), np.zeros(3)) + rng.normal(0, 0.01, (10, 12, 1))
    nrm = rng.normal(size=(10, 12, 3)) * 0.3 + np.array([0, -1.0, 0])
    alpha = rng.uniform(0.5, 1, (10, 12, 1))
    Z = mi.TensorXf(z.astype(np.float32))
    N = mi.TensorXf(nrm.astype(np.float32))
    dr.enable_grad(Z, N)
    loss = normal_consistency(N, Z, mi.TensorXf(alpha.astype(np.float32)), cam)
    dr.backward(loss)
    gz, gn = np.asarray(dr.grad(Z).numpy(), np.float64), np.asarray(dr.grad(N).numpy(), np.float64)

    def f(zz, nn):
        return float(normal_consistency(mi.TensorXf(nn.astype(np.float32)), mi.TensorXf(zz.astype(np.float32)),
                                        mi.TensorXf(alpha.astype(np.float32)), cam)[0])
    for (i, j) in [(4, 5), (6, 3), (2, 8)]:
        e = np.zeros_like(z)
        e[i, j, 0] = 1e-3
        fd = (f(z + e, nrm) - f(z - e, nrm)) / 2e-3
        assert abs(fd - gz[i, j, 0]) < 2e-3 * max(1.0, abs(gz[i, j, 0])), (fd, gz[i, j, 0])
        e = np.zeros_like(nrm)
        e[i, j, 1] = 1e-3
        fd = (f(z, nrm + e) - f(z, nrm - e)) / 2e-3
        assert abs(fd - gn[i, j, 1]) < 1e-3 * max(1.0, abs(gn[i, j, 1]))


def _numpy_normal_consistency(nrm, z, alpha, cam):
    """mean(1 − α·n·n_d) with n_d from the depth map: back-projected pixel centres, central differences,
    normalised, facing the camera, in world space, zero on the border — written here in numpy."""
    H, W = z.shape[:2]
    ys, xs = np.mgrid[0:H, 0:W] + 0.5
    P = np.stack([(xs - cam.cx) / cam.fx * z[..., 0], (ys - cam.cy) / cam.fy * z[..., 0], z[..., 0]], -1)
    nd = np.zeros((H, W, 3))
    c = np.cross(P[1:-1, 2:] - P[1:-1, :-2], P[2:, 1:-1] - P[:-2, 1:-1])
    c /= np.linalg.norm(c, axis=-1, keepdims=True)
    ray = np.stack([(xs - cam.cx) / cam.fx, (ys - cam.cy) / cam.fy, np.ones_like(xs)], -1)[1:-1, 1:-1]
    c = np.where((c * ray).sum(-1, keepdims=True) > 0, -c, c)
    nd[1:-1, 1:-1] = c @ cam.c2w[:3, :3].T
    return float(np.mean(1.0 - (nrm * nd).sum(-1) * alpha[..., 0]))


def test_normal_consistency_value_matches_a_numpy_reference():
    cam = Camera(30.0, 26.0, 7.5, 6.0, 14, 11, Camera.look_at([0.2, -2.0, 0.3], [0, 0, 0], width=14, height=11,
                                                               fov_y_deg=40).c2w)
    rng = np.random.default_rng(5)
    z = _plane_depth(cam, np.array([0.1, -1.0, 0.2]) / np.linalg.norm([0.1, -1.0, 0.2]), np.zeros(3)) \
        + rng.normal(0, 0.02, (11, 14, 1))
    nrm = rng.normal(size=(11, 14, 3)) * 0.4 + np.array([0, -1.0, 0])
    alpha = rng.uniform(0.2, 1, (11, 14, 1))
    f32 = lambda a: mi.TensorXf(a.astype(np.float32))
    v = float(normal_consistency(f32(nrm), f32(z), f32(alpha), cam)[0])
    assert abs(v - _numpy_normal_consistency(nrm, z, alpha, cam)) < 1e-5


def test_depth_normals_backward_is_the_same_bits_at_several_threads():
    """Each depth pixel is read by four neighbours; the adjoint sums them order-free (``render.gather``), so the
    gradient is the same at 16 threads run after run. Float atomics differed within 12 runs in 10/10 tries at
    384² and at 2, 4 or 16 threads; at 192², 4 threads and 4 runs in 9/10, and CI once missed them so."""
    from lgs_mi.losses.geometry import normals_from_depth
    from lgs_mi.render import Camera
    n = 384
    cam = Camera.look_at([0, -2.8, 0.9], [0, 0, 0.9], width=n, height=n, fov_y_deg=40)
    rng = np.random.default_rng(0)
    d0 = (2.5 + 0.3 * rng.random((n, n, 1))).astype(np.float32)
    w = mi.TensorXf(rng.random((n, n, 3)).astype(np.float32))

    def grad():
        d = mi.TensorXf(d0)
        dr.enable_grad(d)
        dr.backward(dr.sum(normals_from_depth(d, cam) * w, axis=None))
        return np.asarray(dr.grad(d).numpy()).copy()
    threads = dr.thread_count()
    dr.set_thread_count(max(16, threads))
    try:
        runs = [grad() for _ in range(12)]
    finally:
        dr.set_thread_count(threads)
    for r in runs[1:]:
        np.testing.assert_array_equal(r, runs[0])
