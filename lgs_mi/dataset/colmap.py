"""Cameras from images alone: COLMAP structure-from-motion through pycolmap, COLMAP model import/export, and the
similarity alignment and error measures used to check the result (issue 5 §1).

Settings follow ``docs/sources.md`` §3 (measured on 72 synthetic renders of a clothed Anny body):
SIFT ``peak_threshold`` 0.002 (the default 0.0067 finds ~150 keypoints on clean renders and fails), one shared
SIMPLE_PINHOLE camera, exhaustive matching, incremental mapping, intrinsics fixed when known, no DSP-SIFT, and
**no subject masks by default** (they remove the silhouette keypoints and registered fewer views in every case
measured). COLMAP's own reprojection error does not reveal partial or mirrored (front/back-flipped)
registrations, so :func:`check_rig` looks at the geometry of the result, and on synthetic data
:func:`camera_errors` compares with the GT cameras after a robust similarity fit.

Cameras are :class:`lgs_mi.render.Camera` (OpenCV camera-to-world, pixel centres at +0.5). COLMAP puts pixel
centres at +0.5 too, so principal points carry over unchanged.
"""
from __future__ import annotations

import json
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..geometry import nearest_point_to_lines, rotmat_to_quat
from ..render.camera import Camera

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


class SfMError(RuntimeError):
    """COLMAP could not register the images well enough; the message says what happened and what to try."""


@dataclass
class SfMOptions:
    peak_threshold: float = 0.002
    camera_model: str = "SIMPLE_PINHOLE"      # or PINHOLE
    intrinsics: tuple | None = None           # (fx, fy, cx, cy) kept fixed when given
    use_masks: bool = False                   # restrict features to mask > 0 (findings: it hurts on clean renders)
    mapper: str = "incremental"               # or "global"
    threads: int = 2
    seed: int = 0
    min_images: int = 8


@dataclass
class SfMResult:
    cameras: dict                              # image name -> Camera (SfM frame)
    registered: list
    failed: list
    points: np.ndarray                         # (P, 3) sparse points, SfM frame
    mean_reprojection_error: float
    model_sizes: list                          # registered images of every model COLMAP kept
    seconds: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {"registered": len(self.registered), "images": len(self.registered) + len(self.failed),
                "failed": list(self.failed), "points3D": int(len(self.points)),
                "mean_reprojection_error_px": float(self.mean_reprojection_error), "model_sizes": self.model_sizes,
                "seconds": self.seconds}


def list_images(image_dir: Path) -> list:
    return sorted(p.name for p in Path(image_dir).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def run_sfm(image_dir, work_dir, opts: SfMOptions | None = None, mask_dir=None, progress=print) -> SfMResult:
    """Feature extraction, exhaustive matching and mapping of every image in ``image_dir`` (RGB; no alpha)."""
    import pycolmap
    opts = opts or SfMOptions()
    image_dir, work = Path(image_dir), Path(work_dir)
    names = list_images(image_dir)
    if len(names) < opts.min_images:
        raise SfMError(f"{image_dir}: {len(names)} images; COLMAP needs at least {opts.min_images} overlapping "
                       f"views of the subject (72 around it register best)")
    sizes = {_image_size(image_dir / n) for n in names}
    if len(sizes) > 1 and opts.intrinsics is None:
        raise SfMError(f"{image_dir}: images have different sizes {sorted(sizes)}; one shared camera needs one "
                       f"size — resize them or give the cameras (--cameras transforms.json)")
    if work.exists():
        shutil.rmtree(work)
    (work / "sparse").mkdir(parents=True)
    db = work / "database.db"
    pycolmap.set_random_seed(opts.seed)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = opts.camera_model
    if opts.intrinsics is not None:
        fx, fy, cx, cy = opts.intrinsics
        reader.camera_params = (f"{0.5 * (fx + fy)},{cx},{cy}" if opts.camera_model == "SIMPLE_PINHOLE"
                                else f"{fx},{fy},{cx},{cy}")
    if opts.use_masks and mask_dir is not None:
        reader.mask_path = str(_colmap_masks(Path(mask_dir), names, work / "masks"))
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = opts.threads
    ext.sift.peak_threshold = opts.peak_threshold
    t = {}
    t0 = time.perf_counter()
    pycolmap.extract_features(db, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
    t["extract"] = time.perf_counter() - t0
    mopt = pycolmap.FeatureMatchingOptions()
    mopt.num_threads = opts.threads
    t0 = time.perf_counter()
    pycolmap.match_exhaustive(db, matching_options=mopt, device=pycolmap.Device.cpu)
    t["match"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if opts.mapper == "global":
        recs = pycolmap.global_mapping(db, image_dir, work / "sparse")
    else:
        mp = pycolmap.IncrementalPipelineOptions()
        mp.num_threads = opts.threads
        mp.random_seed = opts.seed
        if opts.intrinsics is not None:
            mp.ba_refine_focal_length = False
            mp.ba_refine_principal_point = False
            mp.ba_refine_extra_params = False
        recs = pycolmap.incremental_mapping(db, image_dir, work / "sparse", options=mp)
    t["map"] = time.perf_counter() - t0
    if not recs:
        raise SfMError(f"COLMAP registered no model from {len(names)} images. Likely too few features: plain "
                       f"clothing on a uniform background, or images under 512 px (see README: 'cameras from "
                       f"photos'); use higher resolution, textured clothing or background, or give --cameras")
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    cams = reconstruction_cameras(rec)
    reg = sorted(cams)
    failed = [n for n in names if n not in cams]
    pts = np.array([p.xyz for p in rec.points3D.values()]) if rec.num_points3D() else np.zeros((0, 3))
    return SfMResult(cams, reg, failed, pts, float(rec.compute_mean_reprojection_error()),
                     sorted((r.num_reg_images() for r in recs.values()), reverse=True), t)


def _image_size(p: Path) -> tuple:
    from PIL import Image
    with Image.open(p) as im:
        return im.size


def _colmap_masks(mask_dir: Path, names: list, out: Path) -> Path:
    """COLMAP wants ``<mask_path>/<image name>.png`` with 0 = no features."""
    from PIL import Image
    out.mkdir(parents=True, exist_ok=True)
    for n in names:
        src = mask_dir / n
        if not src.is_file():
            src = mask_dir / (Path(n).stem + ".png")
        m = np.asarray(Image.open(src))
        Image.fromarray(((m > 0) * 255).astype(np.uint8)).save(out / f"{n}.png")
    return out


# ---- COLMAP models <-> Camera ------------------------------------------------------------------------------
def reconstruction_cameras(rec) -> dict:
    """Registered images of a pycolmap.Reconstruction as {name: Camera}."""
    out = {}
    for im in rec.images.values():
        if not im.has_pose:
            continue
        cam = rec.cameras[im.camera_id]
        fx, fy, cx, cy = _intrinsics(cam)
        cfw = im.cam_from_world()
        R, tr = np.asarray(cfw.rotation.matrix()), np.asarray(cfw.translation)
        c2w = np.eye(4)
        c2w[:3, :3] = R.T
        c2w[:3, 3] = -R.T @ tr
        out[im.name] = Camera(fx, fy, cx, cy, int(cam.width), int(cam.height), c2w, name=Path(im.name).stem)
    return out


def _intrinsics(cam) -> tuple:
    p = list(cam.params)
    name = cam.model_name if hasattr(cam, "model_name") else str(cam.model)
    if "SIMPLE" in name:     # SIMPLE_PINHOLE f,cx,cy / SIMPLE_RADIAL f,cx,cy,k
        return float(p[0]), float(p[0]), float(p[1]), float(p[2])
    return float(p[0]), float(p[1]), float(p[2]), float(p[3])


def read_colmap_model(path) -> dict:
    """A COLMAP sparse model folder (binary or text) → {image name: Camera}."""
    import pycolmap
    path = Path(path)
    if not ((path / "images.bin").is_file() or (path / "images.txt").is_file()):
        raise ValueError(f"{path}: not a COLMAP model (no images.bin / images.txt)")
    return reconstruction_cameras(pycolmap.Reconstruction(str(path)))


def write_colmap_model(cameras: dict, path, binary: bool = True) -> Path:
    """{image name: Camera} → a COLMAP model (PINHOLE cameras, one per distinct intrinsics; no points)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    intr, cam_ids = {}, {}
    for name, c in cameras.items():
        key = (c.width, c.height, round(c.fx, 6), round(c.fy, 6), round(c.cx, 6), round(c.cy, 6))
        cam_ids[name] = intr.setdefault(key, len(intr) + 1)
    if not binary:
        _write_text_model(path, intr, cam_ids, cameras)
        return path
    # a binary model is written from a text one built in a private temporary folder (never one of the user's),
    # removed whether or not pycolmap could read it back
    import pycolmap
    with tempfile.TemporaryDirectory(prefix="lgs_mi_colmap_") as txt:
        _write_text_model(Path(txt), intr, cam_ids, cameras)
        pycolmap.Reconstruction(txt).write_binary(str(path))
    return path


def _write_text_model(txt: Path, intr: dict, cam_ids: dict, cameras: dict) -> None:
    with open(txt / "cameras.txt", "w") as f:
        f.write("# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        for (w, h, fx, fy, cx, cy), i in intr.items():
            f.write(f"{i} PINHOLE {w} {h} " + " ".join(_num(v) for v in (fx, fy, cx, cy)) + "\n")
    with open(txt / "images.txt", "w") as f:
        f.write("# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n# POINTS2D[] as (X, Y, POINT3D_ID)\n")
        for k, (name, c) in enumerate(sorted(cameras.items()), start=1):
            w2c = c.w2c
            q = rotmat_to_quat(w2c[:3, :3])   # (w, x, y, z), w ≥ 0: COLMAP's order
            t = w2c[:3, 3]
            f.write(f"{k} " + " ".join(_num(v) for v in (*q, *t)) + f" {cam_ids[name]} {name}\n\n")
    (txt / "points3D.txt").write_text("# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[]\n")


def _num(v) -> str:
    return f"{float(v):.17g}"


# ---- alignment and errors ---------------------------------------------------------------------------------
def umeyama(src: np.ndarray, dst: np.ndarray, scale: bool = True) -> tuple:
    """Similarity (s, R, t) minimising Σ|s R src + t − dst|² (Umeyama 1991)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / a.var(0).sum()) if scale else 1.0
    return s, R, md - s * R @ ms


def robust_similarity(src: np.ndarray, dst: np.ndarray, tol: float, iters: int = 500, seed: int = 0) -> tuple:
    """RANSAC over 3-point similarities (inlier: |s R src + t − dst| < tol), refit on the inliers."""
    rng = np.random.default_rng(seed)
    n = len(src)
    best = np.ones(n, bool)
    if n >= 4:
        best_count = -1
        for _ in range(iters):
            idx = rng.choice(n, 3, replace=False)
            s, R, t = umeyama(src[idx], dst[idx])
            inl = np.linalg.norm(s * src @ R.T + t - dst, axis=1) < tol
            if inl.sum() > best_count:
                best, best_count = inl, inl.sum()
    s, R, t = umeyama(src[best], dst[best])
    return s, R, t, best


def transform_camera(c: Camera, s: float, R: np.ndarray, t: np.ndarray) -> Camera:
    """Apply the similarity x → s R x + t to a camera (its rotation turns, its centre moves; intrinsics stay)."""
    c2w = np.eye(4)
    c2w[:3, :3] = R @ c.c2w[:3, :3]
    c2w[:3, 3] = s * R @ c.c2w[:3, 3] + t
    return Camera(c.fx, c.fy, c.cx, c.cy, c.width, c.height, c2w, name=c.name)


def rotation_error_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle of Ra Rbᵀ (stable for small angles: from the antisymmetric part and the trace)."""
    M = np.asarray(Ra, np.float64) @ np.asarray(Rb, np.float64).T
    sin = np.linalg.norm([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]]) / 2
    cos = (np.trace(M) - 1) / 2
    return float(np.degrees(np.arctan2(sin, cos)))


def camera_errors(est: dict, gt: dict, centre: np.ndarray | None = None) -> dict:
    """Per-image rotation (degrees) and centre error (fraction of the GT camera distance to ``centre``) after a
    robust similarity from the estimated to the GT centres (inliers within 5 % of the distance). An image is
    'wrong' with a rotation error > 5° or a centre error > 5 % (mirrored registrations land there)."""
    names = sorted(set(est) & set(gt))
    if len(names) < 3:
        raise ValueError(f"camera_errors: {len(names)} images in common; need 3")
    P = np.array([est[n].center for n in names])
    Q = np.array([gt[n].center for n in names])
    centre = Q.mean(0) if centre is None else np.asarray(centre)
    dist = np.linalg.norm(Q - centre, axis=1)
    s, R, t, inl = robust_similarity(P, Q, 0.05 * float(np.median(dist)))
    rows = {}
    for i, n in enumerate(names):
        a = transform_camera(est[n], s, R, t)
        rot = rotation_error_deg(a.c2w[:3, :3], _orthonormal(gt[n].c2w[:3, :3]))
        ctr = float(np.linalg.norm(a.center - gt[n].center) / dist[i])
        rows[n] = {"rotation_deg": rot, "centre_rel": ctr, "wrong": bool(rot > 5 or ctr > 0.05)}
    rot = np.array([r["rotation_deg"] for r in rows.values()])
    ctr = np.array([r["centre_rel"] for r in rows.values()])
    return {"images": len(names), "wrong": [n for n, r in rows.items() if r["wrong"]],
            "rotation_deg_median": float(np.median(rot)), "rotation_deg_max": float(rot.max()),
            "centre_rel_median": float(np.median(ctr)), "centre_rel_max": float(ctr.max()),
            "similarity": {"scale": s, "R": R.tolist(), "t": t.tolist()}, "per_image": rows}


def _orthonormal(R):
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def look_at_point(cameras) -> np.ndarray:
    """The point nearest to every camera's optical axis."""
    cams = list(cameras)
    return nearest_point_to_lines([c.center for c in cams], [c.forward for c in cams])


def check_rig(cameras: dict, points: np.ndarray | None = None) -> list:
    """Plausibility of an object-centred capture without GT: every camera looks at the common centre (the
    point nearest to all optical axes) within 25°, and camera distances to it agree within a factor 2.
    Returns the problems found (names and numbers); empty when the rig looks like a capture around a subject."""
    names = sorted(cameras)
    C = np.array([cameras[n].center for n in names])
    F = np.array([cameras[n].forward for n in names])
    x = nearest_point_to_lines(C, F)
    v = x - C
    d = np.linalg.norm(v, axis=1)
    ang = np.degrees(np.arccos(np.clip((v / d[:, None] * F).sum(1), -1, 1)))
    problems = []
    off = [n for n, a in zip(names, ang) if a > 25]
    if off:
        problems.append(f"{len(off)} cameras do not look at the common centre (>25°): {off[:8]}")
    med = float(np.median(d))
    far = [n for n, di in zip(names, d) if di > 2 * med or di < 0.5 * med]
    if far:
        problems.append(f"{len(far)} cameras are at odd distances from the centre (median {med:.3g}): {far[:8]}")
    return problems


# ---- transforms.json <-> COLMAP ----------------------------------------------------------------------------
def cameras_to_transforms(cameras: dict, image_prefix: str = "images/") -> dict:
    """{image name: Camera} → a transforms.json dict (OpenGL c2w frames, per-frame intrinsics)."""
    any_cam = next(iter(cameras.values()))
    frames = []
    for name, c in sorted(cameras.items()):
        f = c.to_nerf()
        f["file_path"] = image_prefix + name
        frames.append(f)
    return {"w": any_cam.width, "h": any_cam.height, "camera_model": "PINHOLE", "frames": frames,
            "convention": "transform_matrix is OpenGL camera-to-world (x right, y up, z back); pixel centres at +0.5"}


def read_transforms(path) -> dict:
    """A ``transforms.json`` read and checked (JSON, ``w``/``h`` or per-frame sizes, frames with ``file_path`` and a
    camera); errors name the file and the frame."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: file not found (a transforms.json of cameras)")
    try:
        tf = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(tf, dict) or not isinstance(tf.get("frames"), list) or not tf["frames"]:
        raise ValueError(f"{path}: needs 'frames', a non-empty list of cameras (NeRF transforms.json)")
    for split in ("frames", "test_frames"):
        for i, f in enumerate(tf.get(split) or []):
            if not isinstance(f, dict) or "file_path" not in f:
                raise ValueError(f"{path}: {split}[{i}]: needs 'file_path'")
            try:
                Camera.from_nerf(f, {"w": tf.get("w"), "h": tf.get("h")}, name=str(f["file_path"]))
            except (ValueError, TypeError) as e:
                raise ValueError(f"{path}: {split}[{i}]: {e}") from None
    return tf


def transforms_cameras(tf: dict, split: str = "frames") -> dict:
    """transforms.json dict → {image file name: Camera}."""
    return {Path(f["file_path"]).name: Camera.from_nerf(f, {"w": tf["w"], "h": tf["h"]},
                                                        name=Path(f["file_path"]).stem) for f in tf[split]}


def export_transforms_to_colmap(transforms_path, out_dir, binary: bool = True) -> Path:
    tf = read_transforms(transforms_path)
    cams = transforms_cameras(tf)
    if tf.get("test_frames"):
        cams.update(transforms_cameras(tf, "test_frames"))
    return write_colmap_model(cams, out_dir, binary)


def import_colmap_to_transforms(model_dir, out_path, image_prefix: str = "images/") -> dict:
    tf = cameras_to_transforms(read_colmap_model(model_dir), image_prefix)
    Path(out_path).write_text(json.dumps(tf, indent=1))
    return tf
