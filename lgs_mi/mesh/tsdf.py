"""TSDF fusion of rendered depth maps around the canonical surfels, marching cubes, cleanup.

Voxel size = (subject bounding-box diagonal) / ``resolution`` (default 256: ~7 mm for a 1.9 m subject);
truncation = 5 voxels (the 2DGS default ``sdf_trunc = 5·voxel``, recipe §3.5); expected depth (LayerGS's
``depth_ratio = 0``), fused where the rendered alpha > 0.5 (2DGS zeroes depth outside the mask). Pixels with
alpha ≤ 0.5 count as free space (+1 for every voxel on their ray): without that, voxels seen only through
background pixels stay unobserved. Voxels more than one truncation behind every surface are never observed
and are left out of marching cubes (its ``mask``), as Open3D skips zero-weight voxels; filling them with +1
instead makes a second, inner wall at the back of the truncation band (measured: 24 % of the vertices of a
stage-1 mesh lay > 2 cm from the scan before this). Cameras: a sphere of ``views`` cameras around the
canonical subject (3 elevations). pymeshlab then drops components under 5 % of the largest and applies two
Taubin smoothing steps (λ 0.5, μ −0.53).
"""
from __future__ import annotations

import numpy as np


def fuse(depths, cameras, lo, hi, voxel: float, trunc: float):
    """Fuse depth maps ((H,W) camera z, 0 = empty) into a TSDF over the box [lo, hi]: (tsdf, weights, origin).

    One Dr.Jit kernel per view over every voxel (every value opaque, so all views share one compiled kernel): a
    voxel in front of the camera inside its image takes the depth of the pixel it projects into (floor of the pixel
    coordinates), a background pixel (depth 0) as free space along the whole ray; where sdf = depth − z > −trunc it
    takes the running mean of clip(sdf / trunc, −1, 1). The precision is that of the numpy loop it replaced
    (``tests/test_mesh_tsdf.py`` keeps it and checks this against it): projection and sdf in float64, the running
    mean stored in float32; the projection sums in its own order (numpy's goes through BLAS), so a voxel that
    projects onto a pixel edge to the last bit may land in the neighbouring pixel. 48 views of 1.85 M voxels on
    2 cores: 5.8 → 0.5 s."""
    import drjit as dr
    import mitsuba as mi
    shape = np.ceil((hi - lo) / voxel).astype(int) + 1
    n = int(np.prod(shape))
    idx = dr.arange(mi.UInt32, n)
    ny_nz = int(shape[1] * shape[2])
    i, r = idx // ny_nz, idx % ny_nz
    j, k = r // int(shape[2]), r % int(shape[2])
    f = lambda v: dr.opaque(mi.Float64, float(v))
    pts = [f(lo[a]) + f(voxel) * mi.Float64(q) for a, q in enumerate((i, j, k))]
    dr.eval(pts)
    tsdf = dr.opaque(mi.Float, 1.0, n)
    wsum = dr.opaque(mi.Float, 0.0, n)
    for depth, cam in zip(depths, cameras):
        w2c = cam.w2c
        pc = [pts[0] * f(w2c[row, 0]) + pts[1] * f(w2c[row, 1]) + pts[2] * f(w2c[row, 2]) + f(w2c[row, 3])
              for row in range(3)]
        z = pc[2]
        u = f(cam.fx) * pc[0] / z + f(cam.cx)
        v = f(cam.fy) * pc[1] / z + f(cam.cy)
        fu, fv = dr.floor(u), dr.floor(v)
        x, y = mi.Int32(fu), mi.Int32(fv)
        W, H = dr.opaque(mi.Int32, cam.width), dr.opaque(mi.Int32, cam.height)
        ok = (z > 0) & (fu >= 0) & (fu < W) & (fv >= 0) & (fv < H)
        dmap = mi.Float(np.ascontiguousarray(depth, np.float32).ravel())
        d = mi.Float64(dr.gather(mi.Float, dmap, mi.UInt32(dr.select(ok, y * W + x, 0)), ok))
        d = dr.select(ok & (d <= 0), dr.inf, d)      # background pixel: free space along the whole ray
        sdf = d - z
        ok &= sdf > -f(trunc)
        s = dr.clip(sdf / f(trunc), -1.0, 1.0)
        mean = (mi.Float64(tsdf * wsum) + s) / mi.Float64(wsum + 1.0)
        tsdf = dr.select(ok, mi.Float(mean), tsdf)
        wsum = dr.select(ok, wsum + 1.0, wsum)
        dr.eval(tsdf, wsum)
    return (tsdf.numpy().reshape(shape), wsum.numpy().reshape(shape), np.asarray(lo))


def marching_cubes(tsdf, weights, origin, voxel):
    from skimage import measure
    seen = weights > 0
    vol = np.where(seen, tsdf, -1.0)   # unseen = behind every surface
    v, f, _, _ = measure.marching_cubes(vol, level=0.0, spacing=(voxel, voxel, voxel), mask=seen)
    # with the TSDF positive outside, scikit-image's winding already gives outward normals (checked by the
    # sign of the enclosed volume in the tests)
    return v + origin, f


def cleanup(vertices, faces, min_fraction: float = 0.05, taubin_steps: int = 2):
    import pymeshlab
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertices, faces))
    n = len(faces)
    ms.meshing_remove_connected_component_by_face_number(mincomponentsize=int(min_fraction * n))
    if taubin_steps:
        ms.apply_coord_taubin_smoothing(lambda_=0.5, mu=-0.53, stepsmoothnum=taubin_steps)
    m = ms.current_mesh()
    return m.vertex_matrix().copy(), m.face_matrix().copy()


def sphere_cameras(center, radius, views: int = 48, res: int = 256, fov: float = 40.0):
    from ..render.camera import Camera
    cams = []
    els = (-20.0, 10.0, 40.0)
    per = max(1, views // len(els))
    dist = 1.1 * radius / np.sin(np.radians(fov) / 2)
    for e in els:
        for a in range(per):
            az, el = np.radians(360.0 * a / per + 15 * (e > 0)), np.radians(e)
            eye = center + dist * np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])
            cams.append(Camera.look_at(eye, center, width=res, height=res, fov_y_deg=fov))
    return cams


def extract_mesh(cloud, resolution: int = 256, views: int = 48, render_res: int = 256, K: int = 32):
    """Canonical mesh (vertices, faces) of a surfel cloud; returns also the fusion parameters."""
    import drjit as dr

    from ..render import RenderOptions, render
    m = np.asarray(cloud.means.numpy(), np.float64)
    lo, hi = m.min(0), m.max(0)
    diag = float(np.linalg.norm(hi - lo))
    voxel = diag / resolution
    trunc = 5 * voxel
    center, radius = 0.5 * (lo + hi), 0.5 * diag
    cams = sphere_cameras(center, radius, views, render_res)
    depths = []
    with dr.suspend_grad():
        for c in cams:
            o = render(cloud, c, RenderOptions(K=K, lowpass_extent=voxel / 4))
            d = o.numpy("depth")[..., 0]
            d[o.numpy("alpha")[..., 0] < 0.5] = 0
            depths.append(d)
    tsdf, w, origin = fuse(depths, cams, lo - 3 * trunc, hi + 3 * trunc, voxel, trunc)
    v, f = marching_cubes(tsdf, w, origin, voxel)
    v, f = cleanup(v, f)
    return v, f, {"voxel": voxel, "trunc": trunc, "views": len(cams), "resolution": resolution}
