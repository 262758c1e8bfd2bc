"""Properties of the renderer that the cross-check does not cover: statistics, caching, bad input."""
import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from lgs_mi.render import Camera, RenderOptions, SurfelStatistics, render
from lgs_mi.render.proxies import CACHE
from lgs_mi.surfels import SurfelCloud


def _cloud(n=30, seed=0, layer=0, offset=(0, 0, 0)):
    rng = np.random.default_rng(seed)
    return SurfelCloud.from_numpy(rng.normal(0, 0.2, (n, 3)) + np.asarray(offset), rng.normal(size=(n, 4)),
                                  np.log(rng.uniform(0.04, 0.1, (n, 2))), rng.normal(1, 1, n),
                                  rgb=rng.random((n, 3)), layer=layer)


CAM = Camera.look_at([0, -2.5, 0.3], [0, 0, 0], width=32, height=24, fov_y_deg=40)


def test_empty_view_gives_background():
    far = _cloud(offset=(0, 0, 50))
    out = render(far, CAM, RenderOptions(background=(0.1, 0.2, 0.3)))
    np.testing.assert_allclose(out.numpy("rgb"), np.broadcast_to([0.1, 0.2, 0.3], (24, 32, 3)), atol=1e-6)
    assert out.numpy("alpha").max() == 0 and out.stats["rays_hit"] == 0


def test_layers_render_together_like_their_concatenation():
    a, b = _cloud(seed=1, layer=0), _cloud(seed=2, layer=1)
    o1 = render([a, b], CAM)
    o2 = render(SurfelCloud.concat([a, b]), CAM)
    for k in ("rgb", "alpha", "depth", "labels"):
        np.testing.assert_array_equal(o1.numpy(k), o2.numpy(k))
    lab = o1.numpy("labels")
    assert lab.shape == (24, 32, 2) and lab[..., 0].max() > 0.1 and lab[..., 1].max() > 0.1
    np.testing.assert_allclose(lab.sum(-1), o1.numpy("alpha")[..., 0], atol=1e-5)


def test_proxy_cache_reuses_and_rebuilds_when_parameters_move():
    c = _cloud(seed=3)
    o1 = render(c, CAM, RenderOptions(lowpass_extent=0.01))
    o2 = render(c, Camera.look_at([0.5, -2.5, 0.3], [0, 0, 0], width=32, height=24, fov_y_deg=40),
                RenderOptions(lowpass_extent=0.01))
    assert not o2.stats["proxy_built"]  # same surfels, another camera: no rebuild
    c.means = c.means + mi.TensorXf(np.full((len(c), 3), 0.01, np.float32))
    o3 = render(c, CAM, RenderOptions(lowpass_extent=0.01))
    assert o3.stats["proxy_built"]
    # the moved cloud must not be rendered with stale proxies
    shift = np.abs(o3.numpy("rgb") - o1.numpy("rgb")).max()
    assert shift > 0.05


def test_saturation_is_counted_not_dropped():
    n = 40
    rng = np.random.default_rng(0)
    means = np.zeros((n, 3))
    means[:, 1] = np.linspace(-0.3, 0.3, n)  # a stack along the view axis
    c = SurfelCloud.from_numpy(means, np.tile([np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0], (n, 1)),
                               np.log(np.full((n, 2), 0.3)), np.full(n, -2.0), rgb=rng.random((n, 3)))
    cam = Camera.look_at([0, -2.5, 0], [0, 0, 0], width=8, height=8, fov_y_deg=10)
    small = render(c, cam, RenderOptions(K=4, max_steps=64))
    big = render(c, cam, RenderOptions(K=64))
    assert small.stats["saturated_rays"] == 64 and small.stats["max_hits"] == 4
    assert big.stats["saturated_rays"] == 0 and big.stats["max_hits"] == n
    assert small.numpy("alpha").max() < big.numpy("alpha").min()


def test_surfel_statistics_after_backward():
    c = _cloud(seed=4)
    c.means = c.means + mi.TensorXf(np.where(np.arange(len(c))[:, None] == 0, 10.0, 0.0).astype(np.float32)
                                    * np.array([[1, 0, 0]], np.float32))  # surfel 0 far out of view
    dr.enable_grad(c.means)
    out = render(c, CAM)
    dr.backward(dr.sum(out.rgb.array))
    s = out.surfel_stats()
    assert not s["visible"][0] and s["grad2d"][0] == 0 and s["max_weight"][0] == 0
    assert s["visible"][1:].sum() >= 20
    assert (s["grad2d"][s["visible"]] > 0).all() and (s["max_weight"] <= 0.99 + 1e-6).all()
    acc = SurfelStatistics(len(c))
    acc.add(out)
    acc.add(out)
    np.testing.assert_array_equal(acc.views_seen, 2 * s["visible"])
    np.testing.assert_allclose(acc.mean_grad2d(), np.where(s["visible"], s["grad2d"], 0), rtol=1e-12)


def test_screen_gradient_matches_projected_position_gradient():
    c = _cloud(seed=5)
    dr.enable_grad(c.means)
    out = render(c, CAM)
    dr.backward(dr.sum(out.rgb.array * out.rgb.array))
    g = np.asarray(dr.grad(c.means).numpy())
    _, z = CAM.project(c.to_numpy()["means"])
    gx = g @ CAM.c2w[:3, 0] * z / CAM.fx
    gy = g @ CAM.c2w[:3, 1] * z / CAM.fy
    np.testing.assert_allclose(out.surfel_stats()["grad2d"], np.hypot(gx, gy), rtol=2e-3, atol=1e-6)


def test_random_background_is_reported_and_seeded():
    c = _cloud(seed=6)
    o1 = render(c, CAM, RenderOptions(background="random", seed=3))
    o2 = render(c, CAM, RenderOptions(background="random", seed=3))
    o3 = render(c, CAM, RenderOptions(background="random", seed=4))
    assert o1.background == o2.background != o3.background
    corner = o1.numpy("rgb")[0, 0]
    np.testing.assert_allclose(corner, o1.background, atol=1e-6)


@pytest.mark.parametrize("kw", [dict(K=0), dict(alpha_min=0.995), dict(T_min=0), dict(background="white"),
                                dict(background=(1, 1)), dict(near=-1), dict(max_steps=2),
                                dict(support_rule="exact"), dict(proxy_shape="circle")])
def test_bad_options(kw):
    with pytest.raises(ValueError, match="RenderOptions"):
        render(_cloud(), CAM, RenderOptions(**kw))


def test_bad_cloud_values_are_caught_before_tracing():
    c = _cloud()
    c.means = mi.TensorXf(np.full((len(c), 3), np.nan, np.float32))
    with pytest.raises(ValueError, match="SurfelCloud.means"):
        render(c, CAM)
    with pytest.raises(ValueError, match="camera"):
        render(_cloud(), "not a camera")


def _grads(cloud, opts):
    means = mi.TensorXf(cloud.means)
    dr.enable_grad(means)
    c = SurfelCloud(means, cloud.quats, cloud.log_scales, cloud.opacity_logits, cloud.sh, cloud.layers)
    out = render(c, CAM64, opts)
    w = mi.TensorXf(np.random.default_rng(5).random(out.rgb.shape).astype(np.float32))
    dr.backward(dr.sum(out.rgb * w, axis=None) + dr.sum(out.depth, axis=None))
    return out, np.asarray(dr.grad(means).numpy())


CAM64 = Camera.look_at([0, -2.5, 0.3], [0, 0, 0], width=64, height=48, fov_y_deg=40)


def test_margin_proxies_are_reused_while_surfels_stay_inside_and_render_exactly():
    """Training's margin reuse (stale proxies + exact re-evaluation + depth re-sort) equals a fresh exact build
    for a cloud that moved by less than the margin, values and gradients; a larger move forces a rebuild.
    (Rays that fill K are the exception: stale order picks which K hits are kept before the re-sort.)"""
    base = _cloud(n=200, seed=7)
    rng = np.random.default_rng(8)
    moved = SurfelCloud.from_numpy(base.means.numpy() + rng.normal(0, 1e-3, (200, 3)),
                                   base.quats.numpy() + rng.normal(0, 3e-3, (200, 4)),
                                   base.log_scales.numpy() + 0.01, base.opacity_logits.numpy(),
                                   rgb=None, sh=base.sh.numpy(), layer=0)
    m = RenderOptions(K=128, proxy_margin=0.2, proxy_max_age=5)   # K large: no ray saturates (see below)
    CACHE.clear()
    assert render(base, CAM64, m).stats["proxy_built"]
    fast, g_fast = _grads(moved, m)
    assert fast.stats["proxy_reused"] and not fast.stats["proxy_built"] and fast.stats["saturated_rays"] == 0
    CACHE.clear()
    exact, g_exact = _grads(moved, RenderOptions(K=128))
    assert exact.stats["proxy_built"]
    # two differences remain: a ray stops once T < T_min (1e-4) in the order it traced, so the last few recorded
    # hits of an opaque ray can differ (O(T_min)); and a hit within ``eval_hits``' support tolerance (1e-3 of E)
    # outside the octagon counts when a larger stale proxy brings it, while the exact proxy's edge misses it: a
    # hit at the support's edge, α a little over α_min (one pixel's normal moves by 1.8e-3 here)
    for k in ("rgb", "alpha", "depth", "normal", "distortion"):
        d = np.abs(fast.numpy(k) - exact.numpy(k))
        assert d.max() < 5e-3 and (d > 2e-6).mean() < 0.005, (k, d.max(), (d > 2e-6).mean())
    rel = np.linalg.norm(g_fast - g_exact) / np.linalg.norm(g_exact)
    assert rel < 1e-3, rel
    # a move beyond the margin is not reused
    far = SurfelCloud.from_numpy(base.means.numpy() + 0.05, base.quats.numpy(), base.log_scales.numpy(),
                                 base.opacity_logits.numpy(), rgb=None, sh=base.sh.numpy(), layer=0)
    CACHE.clear()
    render(base, CAM64, m)
    assert render(far, CAM64, m).stats["proxy_built"]


def test_margin_reuse_resorts_hits_into_depth_order():
    """Two coplanar-ish stacks swap depth order after a move smaller than the margin: the re-sort must give the
    same image as an exact build (without it the stale order composites the wrong surfel in front)."""
    q = np.array([[np.cos(0.7), np.sin(0.7), 0, 0]] * 2)   # planes facing the camera roughly
    base = SurfelCloud.from_numpy(np.array([[0, 0, 0.0], [0, 0.002, 0.0]]), q, np.log(np.full((2, 2), 0.2)),
                                  np.array([3.0, 3.0]), rgb=np.array([[1, 0, 0], [0, 0, 1.0]]), layer=0)
    moved = SurfelCloud.from_numpy(np.array([[0, 0.004, 0.0], [0, 0.002, 0.0]]), q, np.log(np.full((2, 2), 0.2)),
                                   np.array([3.0, 3.0]), rgb=np.array([[1, 0, 0], [0, 0, 1.0]]), layer=0)
    m = RenderOptions(proxy_margin=0.2, proxy_max_age=5)
    CACHE.clear()
    render(base, CAM64, m)
    fast = render(moved, CAM64, m)
    assert fast.stats["proxy_reused"] and fast.stats["resorted_rays"] > 0
    CACHE.clear()
    exact = render(moved, CAM64, RenderOptions())
    np.testing.assert_allclose(fast.numpy("rgb"), exact.numpy("rgb"), atol=2e-6)


def _humanoid_grads(**opts):
    from lgs_mi.shapes import humanoid
    clouds = [SurfelCloud(mi.TensorXf(c.means), mi.TensorXf(c.quats), mi.TensorXf(c.log_scales),
                          mi.TensorXf(c.opacity_logits), mi.TensorXf(c.sh), c.layers) for c in humanoid(20000, seed=3)]
    params = [t for c in clouds for t in c.parameters().values()]
    for t in params:
        dr.enable_grad(t)
    cam = Camera.look_at([0, -2.8, 0.9], [0, 0, 0.9], width=128, height=128, fov_y_deg=40)
    out = render(clouds, cam, RenderOptions(K=64, **opts))
    w = mi.TensorXf(np.random.default_rng(5).random(out.rgb.shape).astype(np.float32))
    dr.backward(dr.sum(out.rgb * w, axis=None) + dr.sum(out.depth, axis=None) + dr.sum(out.distortion, axis=None))
    return [np.asarray(dr.grad(t).numpy()).copy() for t in params] + [out.surfel_stats()["grad2d"]]


def test_backward_pass_is_the_same_bits_at_several_threads():
    """By default the backward pass sums each surfel's slot gradients in fixed point (``render.gather``):
    five runs at 16 threads agree to the bit (float atomics differ from run to run in the last bits), and they
    agree with the float atomics' gradients to float32 rounding."""
    threads = dr.thread_count()
    dr.set_thread_count(max(16, threads))    # more threads than cores (float atomics: 12/12 tries differed at 8)
    try:
        runs = [_humanoid_grads() for _ in range(5)]          # the default options
        atomics = _humanoid_grads(deterministic=False)
    finally:
        dr.set_thread_count(threads)
    for r in runs[1:]:
        for a, b in zip(runs[0], r):
            np.testing.assert_array_equal(a, b)
    for a, b in zip(runs[0], atomics):
        assert np.abs(a - b).max() <= 1e-5 * np.abs(b).max() + 1e-30


def test_fixed_point_sum_is_order_free_and_exact_to_float32():
    """Per surfel, to float32 precision relative to that surfel's own gradients (magnitudes spread over 12 decades
    between surfels, as small and large gradients are); in any order the same bits; NaN kept."""
    from lgs_mi.render.gather import fixed_point_sum
    rng = np.random.default_rng(0)
    n, m = 50, 200000
    ids = rng.integers(0, n, m).astype(np.uint32)
    mag = 10.0 ** rng.uniform(-12, 0, n)
    vals = (rng.normal(size=m) * mag[ids]).astype(np.float32)
    valid = rng.random(m) < 0.9
    ref = np.bincount(ids[valid], weights=vals[valid].astype(np.float64), minlength=n)
    size = np.bincount(ids[valid], weights=np.abs(vals[valid]).astype(np.float64), minlength=n)
    got = np.asarray(fixed_point_sum([mi.Float(vals)], mi.UInt32(ids), mi.Bool(valid), n)[0].numpy())
    assert (np.abs(got - ref) <= 1e-6 * size).all(), np.max(np.abs(got - ref) / size)
    perm = rng.permutation(m)
    again = fixed_point_sum([mi.Float(vals[perm])], mi.UInt32(ids[perm]), mi.Bool(valid[perm]), n)[0]
    np.testing.assert_array_equal(np.asarray(again.numpy()), got)    # any order: the same bits
    zero = fixed_point_sum([mi.Float(np.zeros(m, np.float32))], mi.UInt32(ids), mi.Bool(valid), n)[0]
    assert not np.asarray(zero.numpy()).any()
    bad = vals.copy()
    bad[np.flatnonzero(valid & (ids == 7))[0]] = np.nan
    nan = np.asarray(fixed_point_sum([mi.Float(bad)], mi.UInt32(ids), mi.Bool(valid), n)[0].numpy())
    assert np.isnan(nan[7]) and np.isfinite(np.delete(nan, 7)).all()   # NaN stays visible to the NaN stop
    # several components share each surfel's scale, taken from its peak over all of them: a component 1e4× the
    # first must neither overflow nor cost the first its precision; a NaN in one component shows in every one
    big = vals * np.float32(1e4)
    two = [np.asarray(x.numpy()) for x in fixed_point_sum([mi.Float(vals), mi.Float(big)], mi.UInt32(ids),
                                                          mi.Bool(valid), n)]
    assert (np.abs(two[0] - ref) <= 1e-6 * size).all(), np.max(np.abs(two[0] - ref) / size)
    assert (np.abs(two[1] - 1e4 * ref) <= 1e-6 * 1e4 * size).all(), np.max(np.abs(two[1] - 1e4 * ref) / size / 1e4)
    two = [np.asarray(x.numpy()) for x in fixed_point_sum([mi.Float(bad), mi.Float(vals)], mi.UInt32(ids),
                                                          mi.Bool(valid), n)]
    assert np.isnan(two[0][7]) and np.isnan(two[1][7])
    assert np.isfinite(np.delete(two[0], 7)).all() and np.isfinite(np.delete(two[1], 7)).all()


def test_a_pixel_mask_traces_those_pixels_to_the_same_bits_and_misses_the_rest():
    """``render(..., pixels=M)``: inside M every channel has the bits of the full render and a loss that reads only M
    has the same gradients; outside M the image is a miss (background, zero alpha / depth / labels) and no ray was
    cast there."""
    cloud = _cloud(n=60, seed=4)
    rng = np.random.default_rng(1)
    M = np.zeros((24, 32), bool)
    M[5:17, 8:27] = rng.random((12, 19)) < 0.7
    opts = RenderOptions(background=(0.2, 0.4, 0.6))
    W = mi.TensorXf(np.where(M, rng.random((24, 32)), 0).astype(np.float32)[..., None])
    grads, outs = [], []
    for pixels in (None, M):
        params = cloud.parameters()
        for t in params.values():
            dr.enable_grad(t)
        out = render(cloud, CAM, opts, pixels=pixels)
        dr.backward(dr.sum((out.distortion * W).array) + dr.sum((out.alpha * W).array)
                    + dr.sum((out.rgb * W).array))
        grads.append({k: np.asarray(dr.grad(t).numpy()) for k, t in params.items()})
        outs.append(out)
        for t in params.values():
            dr.disable_grad(t)
    full, part = outs
    assert full.stats["rays_hit"] > part.stats["rays_hit"] > 50 and full.stats["casts_per_ray"] > part.stats["casts_per_ray"]
    for k in ("rgb", "alpha", "depth", "median_depth", "normal", "distortion", "labels"):
        a, b = full.numpy(k), part.numpy(k)
        np.testing.assert_array_equal(a[M], b[M], err_msg=k)
        assert (b[~M] == (np.asarray([0.2, 0.4, 0.6], np.float32) if k == "rgb" else 0)).all(), k
    for k in grads[0]:
        np.testing.assert_array_equal(grads[0][k], grads[1][k], err_msg=k)
    assert all(np.abs(g).max() > 0 for g in grads[1].values())
    with pytest.raises(ValueError, match="pixels"):
        render(cloud, CAM, opts, pixels=M[:10])


def test_opacity_sized_proxies_cast_less_and_render_the_same_bits():
    """``support_rule="opacity"`` sizes a surfel's proxy by where o·exp(−ρ/2) falls below α_min; on surfels much
    larger than a pixel (the low-pass blob inside the proxy either way) it must change no image, only the casts."""
    rng = np.random.default_rng(5)
    n = 80
    axis = rng.normal(size=(n, 3)) * [0.3, 0.05, 0.3]
    quats = np.tile([np.cos(np.pi / 4), -np.sin(np.pi / 4), 0, 0], (n, 1)) + rng.normal(0, 0.1, (n, 4))
    opac = np.concatenate([rng.uniform(0.02, 0.95, n - 2), [0.003, 0.999]])   # one below α_min, one near 1
    cloud = SurfelCloud.from_numpy(axis, quats, np.log(rng.uniform(0.08, 0.15, (n, 2))),
                                   np.log(opac / (1 - opac)), rgb=rng.random((n, 3)))
    outs = [render(cloud, CAM, RenderOptions(support_rule=r, background=(0.3, 0.3, 0.3))) for r in ("fixed", "opacity")]
    for k in ("rgb", "alpha", "depth", "distortion", "labels"):
        np.testing.assert_array_equal(outs[0].numpy(k), outs[1].numpy(k), err_msg=k)
    assert outs[1].stats["casts_per_ray"] < 0.9 * outs[0].stats["casts_per_ray"]
    assert outs[0].stats["hits_per_ray"] == outs[1].stats["hits_per_ray"] > 2


def test_octagon_and_square_proxies_find_the_same_hits():
    """The support is the octagon |ξ| ≤ E_u, |η| ≤ E_v, |ξ|/E_u + |η|/E_v ≤ √2 whichever polygon the rays are cast
    against: the octagon itself or the square around it (whose corners a cast meets for nothing) give the same
    image and gradients, the octagon with fewer casts; ``"auto"`` picks by traced rays per surfel."""
    rng = np.random.default_rng(11)
    n = 120
    # surfels about as large as the camera's pixels' footprint and tilted every way, so many low-pass blobs and
    # grazing hits reach the support's edge
    cloud = SurfelCloud.from_numpy(rng.normal(0, 0.25, (n, 3)), rng.normal(size=(n, 4)),
                                   np.log(rng.uniform(0.01, 0.12, (n, 2))), rng.normal(1, 1.5, n), rgb=rng.random((n, 3)))
    outs, grads = [], []
    for shape in ("square", "octagon"):
        CACHE.clear()
        out, g = _grads(cloud, RenderOptions(proxy_shape=shape))
        assert out.stats["proxy_shape"] == shape
        outs.append(out)
        grads.append(g)
    for k in ("rgb", "alpha", "depth", "normal", "distortion", "labels"):
        d = np.abs(outs[0].numpy(k) - outs[1].numpy(k))
        # a hit within eval_hits' 1e-3 support tolerance past the octagon's slanted edge is found by the square only
        assert d.max() < 2e-3 and (d > 1e-6).mean() < 0.002, (k, d.max(), (d > 1e-6).mean())
    rel = np.linalg.norm(grads[0] - grads[1]) / np.linalg.norm(grads[0])
    assert rel < 1e-3, rel
    assert outs[0].stats["hits_per_ray"] > 1
    assert outs[1].stats["casts_per_ray"] < 0.9 * outs[0].stats["casts_per_ray"]
    # "auto": the octagon where a render traces at least 2 rays per surfel (64·48 rays, 120 surfels), the square
    # where it traces fewer (a 4-pixel mask); margin proxies built fast (llvm) take octagons from 0.02 rays per
    # surfel (the 4 pixels: 0.033; one pixel: 0.008)
    assert render(cloud, CAM64).stats["proxy_shape"] == "octagon"
    mask = np.zeros((48, 64), bool)
    mask[20:22, 30:32] = True
    assert render(cloud, CAM64, pixels=mask).stats["proxy_shape"] == "square"
    fast = mi.variant().startswith("llvm")
    margin = RenderOptions(proxy_margin=0.1)
    assert render(cloud, CAM64, margin, pixels=mask).stats["proxy_shape"] == ("octagon" if fast else "square")
    one = np.zeros((48, 64), bool)
    one[20, 30] = True
    assert render(cloud, CAM64, margin, pixels=one).stats["proxy_shape"] == "square"


def test_margin_proxies_are_built_fast_and_find_the_hits_of_the_high_quality_build():
    """On llvm a margin proxy scene (training replaces it every few renders) is a shape group under one identity
    instance, which Embree builds at its medium quality, without spatial splits; cast through it, the K-buffer of
    every ray holds the same surfels in the same order as through the high-quality scene of the same polygons."""
    from lgs_mi.render.proxies import ProxyScene, proxy_vertices
    from lgs_mi.render.surfel_math import surfel_frame
    from lgs_mi.render.tracer import record
    rng = np.random.default_rng(5)
    n = 1500
    cloud = SurfelCloud.from_numpy(rng.normal(0, 0.25, (n, 3)), rng.normal(size=(n, 4)),
                                   np.log(rng.uniform(0.005, 0.08, (n, 2))), rng.normal(1, 1.5, n), rgb=rng.random((n, 3)))
    cam = Camera.look_at([0, -2.0, 0.2], [0, 0, 0], width=64, height=48, fov_y_deg=40)
    opts = RenderOptions(K=32, lowpass_extent=0.002)
    with dr.suspend_grad():
        S = surfel_frame(cloud, cam, 0.002, opts)
        verts = proxy_vertices(S)
        dr.eval(verts)
        o, d, pix = cam.rays()
        fwd = tuple(dr.opaque(mi.Float, float(v)) for v in cam.forward)
        kbs = []
        for margin in (0.0, 0.1):
            ps = ProxyScene(verts, n, margin=margin)
            assert ps.fast == (margin > 0 and mi.variant().startswith("llvm"))
            kbs.append(record(ps, S, o, d, pix, fwd, opts))
    assert kbs[0].casts > 20_000 and kbs[0].casts == kbs[1].casts
    np.testing.assert_array_equal(kbs[0].rays.numpy(), kbs[1].rays.numpy())
    np.testing.assert_array_equal(kbs[0].ids.numpy(), kbs[1].ids.numpy())


def test_a_move_out_through_a_stale_octagons_slanted_edge_rebuilds_the_proxies():
    """Margin reuse checks the current support octagon against the stale octagon, not only against its box: a
    face-on surfel moved diagonally by 0.17 of its support stays inside the stale box (margin 0.2) but leaves the
    stale octagon at a corner, so the proxies are rebuilt; a move of 0.1 is reused and renders as an exact build."""
    cam = Camera.look_at([0, 0, 3], [0, 0, 0], up=(0, 1, 0), width=48, height=48, fov_y_deg=20)
    mk = lambda dxy: SurfelCloud.from_numpy(np.array([[dxy, dxy, 0.0]]), np.array([[1.0, 0, 0, 0]]),
                                            np.log(np.full((1, 2), 0.1)), np.array([8.0]), rgb=np.full((1, 3), 0.8))
    m = RenderOptions(proxy_margin=0.2, proxy_max_age=5, proxy_shape="octagon")
    E = 0.1 * np.sqrt(2 * np.log(255.0))          # the support of an opaque surfel of scale 0.1 (k = 3.33)
    CACHE.clear()
    assert render(mk(0.0), cam, m).stats["proxy_built"]
    near = render(mk(0.1 * E), cam, m)
    assert near.stats["proxy_reused"]
    CACHE.clear()
    np.testing.assert_allclose(near.numpy("alpha"), render(mk(0.1 * E), cam).numpy("alpha"), atol=1e-6)
    CACHE.clear()
    render(mk(0.0), cam, m)
    assert render(mk(0.17 * E), cam, m).stats["proxy_built"]


def test_margin_proxies_keep_their_slack_for_faint_surfels():
    """With opacity-sized proxies a surfel below α_min has a zero proxy; the margin's slack is the opaque support's,
    so a small move of such a surfel (or a faint one whose opacity rises) reuses the proxies instead of
    rebuilding at every step."""
    base = _cloud(n=60, seed=9)
    logits = base.opacity_logits.numpy().copy()
    logits[:10] = np.log(0.002 / 0.998)      # below 1/255: a zero proxy
    logits[10:20] = np.log(0.02 / 0.98)      # faint: k(o) ≈ 1.6 σ
    mk = lambda dx, dl: SurfelCloud.from_numpy(base.means.numpy() + dx, base.quats.numpy(), base.log_scales.numpy(),
                                               logits + dl, rgb=None, sh=base.sh.numpy(), layer=0)
    m = RenderOptions(proxy_margin=0.1, proxy_max_age=5)
    CACHE.clear()
    assert render(mk(0.0, 0.0), CAM, m).stats["proxy_built"]
    rise = np.zeros(60)
    rise[10:20] = 0.1                        # the faint ones brighten: k(o) grows by about 3 %
    out = render(mk(2e-4, rise), CAM, m)
    assert out.stats["proxy_reused"] and not out.stats["proxy_built"]


def test_scored_renders_average_n_by_n_rays_per_pixel_with_the_pixels_low_pass():
    """``render.render_scored`` (every score: n × n rays per pixel on ``Camera.supersampled``, ``box_average``; the
    renderer divides σ by the finer camera's ``lowpass_scale``) is the mean of n² one-ray renders whose cameras are
    shifted to the sub-pixel centres, each with the pixel's own low-pass: the same rays, the same filter. Small
    surfels, so the low-pass decides their footprint. ``pipeline.repose.render_clouds`` renders through it."""
    from lgs_mi.pipeline.repose import render_clouds
    from lgs_mi.render import SCORED_RAYS_PER_SIDE, box_average, render_scored
    rng = np.random.default_rng(3)
    cloud = SurfelCloud.from_numpy(rng.normal(0, 0.15, (40, 3)), rng.normal(size=(40, 4)),
                                   np.log(rng.uniform(0.002, 0.05, (40, 2))), rng.normal(0.5, 1, 40),
                                   rgb=rng.random((40, 3)))
    centre = np.zeros(3)
    ell = RenderOptions().lowpass_floor(np.linalg.norm(CAM.center - centre), CAM.fx)
    opts = RenderOptions(K=16, background=(1.0, 1.0, 1.0), lowpass_extent=ell)
    assert CAM.supersampled(1) is CAM
    for n in (2, 3):
        fine = CAM.supersampled(n)
        assert (fine.width, fine.height, fine.lowpass_scale) == (n * CAM.width, n * CAM.height, 1.0 / n)
        rgb, alpha = render_scored(lambda cam: render(cloud, cam, opts), CAM, n)
        acc = []
        for a in range(n):
            for b in range(n):
                dx, dy = (a + 0.5) / n - 0.5, (b + 0.5) / n - 0.5   # the sub-pixel centre's offset from the pixel's
                shifted = Camera(CAM.fx, CAM.fy, CAM.cx - dx, CAM.cy - dy, CAM.width, CAM.height, CAM.c2w)
                o = render(cloud, shifted, opts)
                acc.append(np.concatenate([o.numpy("rgb"), o.numpy("alpha")], -1))
        ref = np.mean(acc, 0)
        assert alpha.max() > 0.3 and (alpha > 0.01).mean() > 0.05        # the surfels are in view
        np.testing.assert_allclose(alpha, ref[..., 3:], atol=2e-5)
        np.testing.assert_allclose(rgb, np.clip(ref[..., :3], 0, 1), atol=2e-5)
        if n == SCORED_RAYS_PER_SIDE:
            rc = render_clouds([cloud], [CAM], 16, centre)[0]
            np.testing.assert_array_equal(rc[0], rgb)
            np.testing.assert_array_equal(rc[1], alpha)
    with pytest.raises(ValueError, match="not 2 × n rays"):
        box_average(np.zeros((5, 4, 3)), 2)


def test_options_computed_with_numpy_render_as_plain_numbers():
    """Options that are numpy scalars (a σ or a floor computed with numpy) render the bits of the same plain numbers:
    held as Python numbers, they never meet a Dr.Jit array inside the traced loop."""
    cloud = _cloud()
    o = RenderOptions(K=8, lowpass_sigma_px=np.float64(0.6), lowpass_extent=np.float32(0.01), max_steps=np.int64(20))
    assert type(o.lowpass_sigma_px) is float and type(o.lowpass_extent) is float and type(o.max_steps) is int
    a = render(cloud, CAM, o).numpy("rgb")
    b = render(cloud, CAM, RenderOptions(K=8, lowpass_sigma_px=0.6, lowpass_extent=float(np.float32(0.01)),
                                         max_steps=20)).numpy("rgb")
    np.testing.assert_array_equal(a, b)
