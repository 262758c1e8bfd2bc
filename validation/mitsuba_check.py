"""The second cross-check: our surfel renderer against Mitsuba's own render of a mesh (``lgs-mi validate mitsuba``).

A dense surfel cloud is sampled on a coloured mesh (area-uniform, along the face normals, coloured from the mesh
at each sample) and rendered by ``lgs_mi.render`` through a ``Camera``. The same mesh is ray traced by Mitsuba
through Mitsuba's ``perspective`` sensor, built from the same raw intrinsics and pose — not from our ray
generator: for pixel (i, j) we ask the sensor for the ray at film position ((i + 0.5)/W, (j + 0.5)/H), so the
pixel-centre convention, the focal lengths, the principal point (Mitsuba's ``principal_point_offset_x/y``, in
film units along its own camera axes: −(cx − W/2)/W, −(cy − H/2)/H) and the camera frame (Mitsuba looks along +z with +x to the left and +y up: ``to_world`` =
c2w·diag(−1, −1, 1, 1)) are all Mitsuba's. fx ≠ fy becomes the film's aspect ratio (W/fx)/(H/fy): Mitsuba's
pixels are square, and only the film position of each ray is used. Compared per camera of a rig that has a plain
camera, a rolled one with an off-centre principal point, and one with fx ≠ fy as well:

- **depth**: median and 90th percentile of |z_ours − z_Mitsuba| over pixels both see as solid (our alpha > 0.99),
  against a fraction of the surfel σ (camera-space z in both: our median depth, Mitsuba's hit point);
- **silhouette**: identical up to the surfel footprint — the share of Mitsuba's hit pixels (eroded by one pixel)
  that our alpha > 0.5 covers, and the share of ours within one pixel of a Mitsuba hit; the plain IoU is reported;
- **colour**: PSNR of our colour against the mesh albedo at Mitsuba's hit (the surfels carry the mesh's colour at
  their samples, so this is limited by the surfel blur).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# measured on the built-in mesh (docs/validation.md), worst camera: depth 0.13σ / 0.90σ, silhouette 1.000, 32.6 dB
TOL = {"depth_median_sigma": 0.3, "depth_p90_sigma": 2.5, "silhouette": 0.99, "psnr_db": 28.0}


@dataclass
class RigCamera:
    name: str
    eye: tuple
    target: tuple
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    roll_deg: float = 0.0


@dataclass
class MitsubaCheckConfig:
    surfels: int = 30000
    resolution: int = 128
    seed: int = 0
    sigma_factor: float = 1.0   # surfel σ = factor · sqrt(area / N)
    tol: dict = field(default_factory=lambda: dict(TOL))


def builtin_mesh():
    """A coloured test body: an ellipsoid with a torus round its waist, smooth vertex colours (linear RGB)."""
    import trimesh

    from lgs_mi.scan.mesh import TexturedMesh
    body = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    body.apply_scale([0.28, 0.22, 0.5])
    ring = trimesh.creation.torus(major_radius=0.3, minor_radius=0.07, major_sections=96, minor_sections=32)
    ring.apply_translation([0.0, 0.0, 0.05])
    parts = []
    for name, m in (("body", body), ("ring", ring)):
        v = np.asarray(m.vertices)
        col = 0.5 + 0.35 * np.stack([np.sin(7 * v[:, 0] + 1), np.sin(5 * v[:, 1] + 6 * v[:, 2]),
                                     np.cos(9 * v[:, 2] - 2 * v[:, 0])], 1)
        parts.append(TexturedMesh(name, v, np.asarray(m.faces), 1, vertex_colors=col))
    return parts


def rig(centre, radius: float, resolution: int) -> list:
    """Three cameras around ``centre``: plain, rolled with an off-centre principal point, and fx ≠ fy as well."""
    W = H = int(resolution)
    f = 0.5 * H / math.tan(math.radians(21.0))
    c = np.asarray(centre, dtype=np.float64)
    d = 1.15 * radius / math.tan(math.radians(21.0))   # the subject fills most of the frame
    eye = lambda az, el: tuple(c + d * np.array([math.cos(el) * math.sin(az), -math.cos(el) * math.cos(az),
                                                 math.sin(el)]))
    return [RigCamera("plain", eye(0.3, 0.15), tuple(c), W, H, f, f, W / 2, H / 2),
            RigCamera("roll_offset", eye(2.2, -0.1), tuple(c), W, H, f, f, W / 2 + 5.5, H / 2 - 3.25, 23.0),
            RigCamera("fx_ne_fy", eye(4.0, 0.35), tuple(c), W, H, 1.25 * f, f, W / 2 - 4.0, H / 2 + 2.5, -31.0)]


def _c2w(rc: RigCamera) -> np.ndarray:
    """OpenCV camera-to-world from eye / target / roll (z up), written here, not taken from ``Camera.look_at``."""
    eye, tgt = np.asarray(rc.eye), np.asarray(rc.target)
    z = (tgt - eye) / np.linalg.norm(tgt - eye)
    up = np.array([0.0, 0.0, 1.0])
    y = -(up - (up @ z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    a = math.radians(rc.roll_deg)
    x, y = math.cos(a) * x + math.sin(a) * y, -math.sin(a) * x + math.cos(a) * y
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


def surfels_on(meshes, n: int, rng, sigma_factor: float):
    """(SurfelCloud, σ): ``n`` surfels on the meshes by area, along face normals, coloured from the meshes."""
    from lgs_mi.geometry import quats_from_normals
    from lgs_mi.scan.mesh import sample_surface_points
    from lgs_mi.surfels import SH_C0, SurfelCloud
    pts, nrm, col, area = sample_surface_points(meshes, n, rng)
    sigma = sigma_factor * math.sqrt(area / len(pts))
    sh = ((col - 0.5) / SH_C0)[:, None, :]
    cloud = SurfelCloud.from_numpy(pts, quats_from_normals(nrm, rng), np.full((len(pts), 2), math.log(sigma)),
                                   np.full(len(pts), math.log(0.99 / 0.01)), sh=sh)
    return cloud, sigma


def mitsuba_view(scene, rc: RigCamera):
    """Depth (camera z), hit mask and albedo per pixel from Mitsuba's perspective sensor."""
    import drjit as dr
    import mitsuba as mi
    W, H = rc.width, rc.height
    # Mitsuba pixels are square: the film's aspect carries fx ≠ fy; only film positions are sampled below
    aspect = (W / rc.fx) / (H / rc.fy)
    film_h = 1000
    film_w = int(round(aspect * film_h))
    c2w = _c2w(rc) @ np.diag([-1.0, -1.0, 1.0, 1.0])
    sensor = mi.load_dict({
        "type": "perspective", "fov_axis": "x", "fov": math.degrees(2 * math.atan(0.5 * W / rc.fx)),
        "principal_point_offset_x": -(rc.cx - W / 2) / W, "principal_point_offset_y": -(rc.cy - H / 2) / H,
        "near_clip": 1e-3, "far_clip": 1e3, "to_world": mi.ScalarTransform4f(c2w.tolist()),
        "film": {"type": "hdrfilm", "width": film_w, "height": film_h, "rfilter": {"type": "box"}}})
    j = dr.arange(mi.UInt32, W * H)
    pos = mi.Point2f((mi.Float(j % W) + 0.5) / W, (mi.Float(j // W) + 0.5) / H)
    ray, _ = sensor.sample_ray(0.0, 0.0, pos, mi.Point2f(0.5, 0.5))
    si = scene.ray_intersect(ray)
    hit = si.is_valid()
    fwd = mi.Vector3f(*[float(v) for v in c2w[:3, 2]])
    eye = mi.Point3f(*[float(v) for v in c2w[:3, 3]])
    z = dr.select(hit, dr.dot(si.p - eye, fwd), 0.0)
    alb = si.bsdf().eval_diffuse_reflectance(si, hit)
    dr.eval(z, hit, alb)
    return (np.asarray(z.numpy()).reshape(H, W), np.asarray(hit.numpy()).reshape(H, W),
            np.stack([np.asarray(c.numpy()) for c in (alb.x, alb.y, alb.z)], -1).reshape(H, W, 3))


def compare(ours: dict, mits: tuple, sigma: float, tol: dict) -> dict:
    z_m, hit, alb = mits
    alpha, depth, rgb = ours["alpha"][..., 0], ours["median_depth"][..., 0], ours["rgb"]
    solid = hit & (alpha > 0.99)
    dz = np.abs(depth - z_m)[solid]
    from scipy.ndimage import binary_dilation, binary_erosion
    ours_mask = alpha > 0.5
    iou = float((ours_mask & hit).sum() / max((ours_mask | hit).sum(), 1))
    core, near = binary_erosion(hit), binary_dilation(hit)
    covered = float((ours_mask & core).sum() / max(core.sum(), 1))
    inside = float((ours_mask & near).sum() / max(ours_mask.sum(), 1))
    both = hit & ours_mask
    mse = float(np.mean((rgb[both] - alb[both]) ** 2)) if both.any() else 1.0
    r = {"solid_pixels": int(solid.sum()), "depth_median_m": float(np.median(dz)) if dz.size else float("inf"),
         "depth_p90_m": float(np.percentile(dz, 90)) if dz.size else float("inf"), "iou": iou,
         "silhouette": min(covered, inside), "covered": covered, "inside": inside,
         "psnr_db": float(10 * np.log10(1.0 / max(mse, 1e-12)))}
    r["depth_median_sigma"] = r["depth_median_m"] / sigma
    r["depth_p90_sigma"] = r["depth_p90_m"] / sigma
    r["pass"] = (r["depth_median_sigma"] <= tol["depth_median_sigma"] and r["depth_p90_sigma"] <= tol["depth_p90_sigma"]
                 and r["silhouette"] >= tol["silhouette"] and r["psnr_db"] >= tol["psnr_db"] and r["solid_pixels"] > 0)
    return r


def run_mitsuba_check(cfg: MitsubaCheckConfig | None = None, meshes=None, source: str = "built-in mesh",
                      out=None) -> dict:
    """Render the rig both ways and compare; ``out``: a folder for a side-by-side picture per camera."""
    from lgs_mi import backend
    backend.init()
    from lgs_mi.dataset.mitsuba_gt import GTScene
    from lgs_mi.render import Camera, RenderOptions, render
    cfg = cfg or MitsubaCheckConfig()
    meshes = meshes or builtin_mesh()
    rng = np.random.default_rng(cfg.seed)
    scene = GTScene(meshes).scene
    cloud, sigma = surfels_on(meshes, cfg.surfels, rng, cfg.sigma_factor)
    allv = np.concatenate([m.vertices for m in meshes])
    lo, hi = allv.min(0), allv.max(0)
    res = {"source": source, "surfels": len(cloud), "sigma_m": sigma, "tolerances": cfg.tol, "cameras": {}}
    pictures = []
    for rc in rig(0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo)), cfg.resolution):
        cam = Camera(rc.fx, rc.fy, rc.cx, rc.cy, rc.width, rc.height, _c2w(rc), name=rc.name)
        o = render(cloud, cam, RenderOptions(K=64, background=(1.0, 1.0, 1.0)))
        ours = {k: o.numpy(k) for k in ("alpha", "median_depth", "rgb")}
        mits = mitsuba_view(scene, rc)
        res["cameras"][rc.name] = compare(ours, mits, sigma, cfg.tol)
        pictures.append((rc.name, ours, mits))
    res["pass"] = all(c["pass"] for c in res["cameras"].values())
    if out is not None:
        _pictures(pictures, out)
    return res


def _pictures(pictures, out) -> None:
    from pathlib import Path

    from lgs_mi.report import save_png
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, ours, (z_m, hit, alb) in pictures:
        mit_rgb = np.where(hit[..., None], alb, 1.0)
        err = np.abs(ours["median_depth"][..., 0] - z_m) * (hit & (ours["alpha"][..., 0] > 0.5))
        err_img = np.repeat(np.clip(err / max(err.max(), 1e-6), 0, 1)[..., None], 3, -1)
        rows.append(np.concatenate([ours["rgb"], mit_rgb, err_img], 1))
    save_png(out / "validate_mitsuba.png", np.concatenate(rows, 0))


def format_table(r: dict) -> str:
    t = r["tolerances"]
    lines = [f"lgs-mi surfels ({r['surfels']}, σ = {1e3 * r['sigma_m']:.1f} mm) vs Mitsuba's render of the "
             f"{r['source']}",
             f"{'camera':12s} {'depth med/σ':>11s} {'p90/σ':>7s} {'silhouette':>10s} {'PSNR dB':>8s} {'(IoU)':>7s}",
             f"{'tolerance':12s} {'≤' + format(t['depth_median_sigma'], '.2f'):>11s} "
             f"{'≤' + format(t['depth_p90_sigma'], '.2f'):>7s} {'≥' + format(t['silhouette'], '.3f'):>10s} "
             f"{'≥' + format(t['psnr_db'], '.1f'):>8s}"]
    for name, c in r["cameras"].items():
        lines.append(f"{name:12s} {c['depth_median_sigma']:11.3f} {c['depth_p90_sigma']:7.3f} {c['silhouette']:10.4f} "
                     f"{c['psnr_db']:8.2f} {c['iou']:7.4f}  {'pass' if c['pass'] else 'FAIL'}")
    lines.append(f"overall: {'PASS' if r['pass'] else 'FAIL'}")
    return "\n".join(lines)
