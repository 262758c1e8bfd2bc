"""TSDF fusion (``lgs_mi.mesh.tsdf.fuse``, one Dr.Jit kernel per view) against the plain numpy loop it replaced."""
import numpy as np
import pytest


def fuse_numpy(depths, cameras, lo, hi, voxel, trunc):
    """The reference: every voxel projected in float64, the running mean updated view by view."""
    shape = np.ceil((hi - lo) / voxel).astype(int) + 1
    g = [lo[i] + voxel * np.arange(shape[i]) for i in range(3)]
    X, Y, Z = np.meshgrid(*g, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    tsdf = np.ones(len(pts), np.float32)
    wsum = np.zeros(len(pts), np.float32)
    for depth, cam in zip(depths, cameras):
        uv, z = cam.project(pts)
        x, y = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        ok = (z > 0) & (x >= 0) & (x < cam.width) & (y >= 0) & (y < cam.height)
        d = np.zeros(len(pts), np.float32)
        d[ok] = depth[y[ok], x[ok]]
        d[ok & (d <= 0)] = np.inf
        sdf = d - z
        ok &= sdf > -trunc
        s = np.clip(sdf / trunc, -1, 1)
        tsdf[ok] = (tsdf[ok] * wsum[ok] + s[ok]) / (wsum[ok] + 1)
        wsum[ok] += 1
    return tsdf.reshape(shape), wsum.reshape(shape)


def sphere_depths(cams, centre, radius):
    """Exact camera-z depth maps of a sphere (0 where the pixel's ray misses it)."""
    out = []
    for c in cams:
        d = c.ray_directions_numpy()
        o = c.center - centre
        b = d @ o
        disc = b * b - (o @ o - radius * radius)
        t = -b - np.sqrt(np.maximum(disc, 0))
        zdir = d @ c.c2w[:3, 2]
        out.append(np.where(disc > 0, t * zdir, 0.0).reshape(c.height, c.width).astype(np.float32))
    return out


@pytest.fixture(scope="module")
def sphere():
    from lgs_mi import backend
    backend.init()
    from lgs_mi.mesh.tsdf import sphere_cameras
    from lgs_mi.render.camera import Camera
    centre, radius = np.array([0.1, -0.2, 0.9]), 0.3
    cams = sphere_cameras(centre, radius, views=12, res=48)
    # and one inside the box, so that some voxels lie behind a camera
    cams.append(Camera.look_at(centre + [0.325, 0.02, 0.01], centre, width=48, height=40, fov_y_deg=100))
    lo, hi = centre - radius, centre + radius
    voxel = 2 * radius / 40
    return sphere_depths(cams, centre, radius), cams, lo - 0.05, hi + 0.05, voxel, 5 * voxel


def test_fuse_matches_the_numpy_loop(sphere):
    from lgs_mi.mesh.tsdf import fuse, marching_cubes
    depths, cams, lo, hi, voxel, trunc = sphere
    t, w, origin = fuse(depths, cams, lo, hi, voxel, trunc)
    t0, w0 = fuse_numpy(depths, cams, lo, hi, voxel, trunc)
    assert t.shape == t0.shape and np.array_equal(origin, lo)
    # the same float64 arithmetic but for the order of the projection's sums: a voxel that projects onto a pixel
    # edge to the last bit may land in the neighbouring pixel (``agrees``)
    assert agrees(t, w, t0, w0)
    assert (w > 0).sum() > 0.5 * w.size
    v, _ = marching_cubes(t, w, origin, voxel)
    r = np.linalg.norm(v - np.array([0.1, -0.2, 0.9]), axis=1)
    assert abs(np.median(r) - 0.3) < 0.25 * voxel


MUTANTS = [
    ("ok &= sdf > -f(trunc)", "ok &= sdf > -f(2 * trunc)"),                       # truncation edge
    ("x, y = mi.Int32(fu), mi.Int32(fv)", "x, y = mi.Int32(dr.round(u)), mi.Int32(fv)"),  # pixel of a voxel
    ("/ mi.Float64(wsum + 1.0)", "/ mi.Float64(wsum + 2.0)"),                      # running mean
    ("d = dr.select(ok & (d <= 0), dr.inf, d)", "d = dr.select(ok & (d < 0), dr.inf, d)"),  # free space
    ("(fu < W)", "(fu <= W)"),                                                     # image edge
    ("ok = (z > 0) & ", "ok = "),                                                  # behind the camera
]


def agrees(t, w, t0, w0) -> bool:
    """At most 1 voxel in 10⁴ of another weight (a pixel edge, above), the rest the same to float32 rounding."""
    same_w = w == w0
    return bool(same_w.mean() >= 1 - 1e-4 and np.abs(t - t0)[same_w].max() < 1e-6)


@pytest.mark.parametrize("old,new", MUTANTS, ids=["truncation", "pixel", "mean", "free_space", "edge", "behind"])
def test_a_planted_bug_in_the_fuse_is_caught(sphere, old, new):
    """Each planted bug in ``fuse``'s source, run as a copy of the function, fails the comparison above."""
    import inspect

    import lgs_mi.mesh.tsdf as tsdf
    src = inspect.getsource(tsdf.fuse)
    assert src.count(old) == 1, old
    ns = {"np": np}
    exec(src.replace(old, new), ns)
    depths, cams, lo, hi, voxel, trunc = sphere
    t0, w0 = fuse_numpy(depths, cams, lo, hi, voxel, trunc)
    t, w, _ = tsdf.fuse(depths, cams, lo, hi, voxel, trunc)
    assert agrees(t, w, t0, w0)
    t, w, _ = ns["fuse"](depths, cams, lo, hi, voxel, trunc)
    assert not agrees(t, w, t0, w0)
