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
    """Fuse depth maps ((H,W) camera z, 0 = empty) into a TSDF over the box [lo, hi]."""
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
        d[ok & (d <= 0)] = np.inf          # background pixel: free space along the whole ray
        sdf = d - z
        ok &= sdf > -trunc
        s = np.clip(sdf / trunc, -1, 1)
        tsdf[ok] = (tsdf[ok] * wsum[ok] + s[ok]) / (wsum[ok] + 1)
        wsum[ok] += 1
    return tsdf.reshape(shape), wsum.reshape(shape), np.asarray(lo)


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
