"""``lgs-mi preprocess IMAGES -o DATASET``: a folder of photos of one static person (plus label masks) becomes a
dataset stage 1 can train on (issue 5 §3).

1. Inputs: ``IMAGES`` (PNG/JPEG, RGB), ``--masks`` label maps of the same names and sizes: 0 background,
   1 skin / body, 2 outer garment, 3 inner garment (``labels.json`` of the synthetic datasets; any segmenter that
   writes such maps will do). Checked before any long step.
2. Cameras: ``--cameras transforms.json`` (NeRF-style, file names matching) skips COLMAP; otherwise COLMAP
   (``colmap.run_sfm``). All images must register (else a clear error naming the ones that did not) and the rig
   check must pass. COLMAP's frame is arbitrary, so it is moved into the body frame: up = the mean camera up
   vector (an upright capture), origin = the point the cameras look at, the first image's camera on −Y (the first
   image should face the subject's front), and metric scale from ``--camera-distance`` (the median camera to
   subject distance in metres), which SfM cannot know.
3. Body: ``body.fit.fit_body`` on the masks → ``body.json`` in the synthetic datasets' format, a picture of the
   fitted body over four views and the fit residuals.
4. Output: ``images/`` RGBA (alpha = mask > 0), ``masks/``, ``transforms.json`` (every ``test_every``-th image
   held out as a test frame), ``labels.json``, ``body.json``, ``dataset.json`` (``"kind": "capture"``: no GT
   folders), ``preprocess.json`` (cameras, fit, timings) and ``fit.png``; written into ``DATASET.partial`` and
   renamed when complete, so a folder that looks finished is.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path

import numpy as np

from ..render.camera import Camera
from .colmap import IMAGE_SUFFIXES, SfMOptions, check_rig, list_images, run_sfm, transforms_cameras

LABELS = {"0": "background", "1": "body", "2": "outer_garment", "3": "inner_garment"}


def check_inputs(images: Path, masks: Path | None) -> list:
    """Names of the images; raises ValueError for missing or mismatched masks before anything runs."""
    from PIL import Image
    images = Path(images)
    if not images.is_dir():
        raise ValueError(f"{images}: not a folder of images")
    names = list_images(images)
    if not names:
        raise ValueError(f"{images}: no {'/'.join(IMAGE_SUFFIXES)} images")
    if masks is None:
        raise ValueError("preprocess: --masks is required (label maps: 0 background, 1 skin, 2 outer garment, "
                         "3 inner garment); the body fit and the training masks come from them")
    bad = []
    for n in names:
        m = Path(masks) / (Path(n).stem + ".png")
        if not m.is_file():
            bad.append(f"{n}: no mask {m.name}")
            continue
        try:
            with Image.open(images / n) as im, Image.open(m) as mk:
                im.load()
                mk.load()
                size, mask_size, vals = im.size, mk.size, np.unique(np.asarray(mk))
        except Exception as e:   # PIL raises several kinds for truncated or foreign files
            bad.append(f"{n} / {m.name}: cannot be decoded ({type(e).__name__}: {e})")
            continue
        if size != mask_size:
            bad.append(f"{n}: image {size} but mask {mask_size}")
        elif not set(vals.tolist()) <= {0, 1, 2, 3}:
            bad.append(f"{n}: mask values {vals.tolist()} outside 0..3")
        elif not (vals > 0).any():
            bad.append(f"{n}: mask is empty (no subject)")
    if bad:
        raise ValueError(f"masks do not match the images ({len(bad)}): " + "; ".join(bad[:6]))
    return names


def to_body_frame(cameras: dict, first: str, camera_distance: float) -> dict:
    """Similarity of an SfM rig into the body frame (docstring, step 2); returns new cameras."""
    from .colmap import look_at_point, transform_camera
    names = sorted(cameras)
    up = np.mean([-cameras[n].c2w[:3, 1] for n in names], 0)   # OpenCV y points down
    up /= np.linalg.norm(up)
    centre = look_at_point([cameras[n] for n in names])
    d = np.median([np.linalg.norm(cameras[n].center - centre) for n in names])
    s = camera_distance / d
    # rotation: up -> +Z, then the first camera's horizontal direction -> -Y
    z = up
    f0 = cameras[first].center - centre
    f0 = f0 - z * (f0 @ z)
    y = -f0 / np.linalg.norm(f0)
    x = np.cross(y, z)
    R = np.stack([x, y, z])            # rows: new axes in SfM coordinates
    t = -s * R @ centre
    return {n: transform_camera(c, s, R, t) for n, c in cameras.items()}


def preprocess(images, out, masks=None, cameras_json=None, camera_distance: float | None = None,
               test_every: int = 9, sfm: SfMOptions | None = None, fit_cfg=None, progress=print,
               force: bool = False) -> dict:
    from PIL import Image

    from ..body import body_model
    from ..body.fit import FitConfig, Observation, fit_body, fit_figure
    from ..report import write_json
    images, out = Path(images), Path(out)
    names = check_inputs(images, Path(masks) if masks else None)
    if cameras_json is None and camera_distance is None:
        raise ValueError("preprocess: COLMAP cannot know metric scale; give --camera-distance (metres from the "
                         "cameras to the subject) or the cameras (--cameras transforms.json)")
    if not test_every or test_every < 2 or len(names) < test_every:
        raise ValueError(f"preprocess: --test-every {test_every} holds out no image of {len(names)} (every n-th image "
                         f"is a held-out test view; training needs some): use 2 <= n <= {len(names)}")
    from ..outputs import check_target, commit, staging
    from .colmap import read_transforms
    tf = read_transforms(cameras_json) if cameras_json else None     # checked before anything is written
    check_target(out, "capture", force)
    tmp = staging(out, "capture")
    (tmp / "images").mkdir(parents=True)
    (tmp / "masks").mkdir()
    rep: dict = {"images": len(names), "seconds": {}}
    t0 = time.perf_counter()
    if cameras_json:
        cams = transforms_cameras(tf)
        if tf.get("test_frames"):
            cams.update(transforms_cameras(tf, "test_frames"))
        missing = [n for n in names if n not in cams]
        if missing:
            raise ValueError(f"{cameras_json}: no camera for {len(missing)} images: {missing[:6]}")
        cams = {n: cams[n] for n in names}
        rep["cameras"] = {"source": str(cameras_json)}
    else:
        progress(f"  COLMAP over {len(names)} images ...")
        r = run_sfm(images, tmp / "colmap", sfm)
        if r.failed:
            raise ValueError(f"COLMAP registered {len(r.registered)} of {len(names)} images; not registered: "
                             f"{r.failed[:12]}{' ...' if len(r.failed) > 12 else ''}. Add views, texture or a "
                             f"background with detail, raise the resolution, or give --cameras")
        probs = check_rig(r.cameras)
        if probs:
            raise ValueError("COLMAP's cameras fail the rig check (possibly mirrored registrations): "
                             + "; ".join(probs))
        cams = to_body_frame(r.cameras, names[0], float(camera_distance))
        rep["cameras"] = {"source": "colmap", **r.summary()}
        shutil.rmtree(tmp / "colmap" / "work", ignore_errors=True)
    rep["seconds"]["cameras"] = time.perf_counter() - t0

    # images as RGBA with the mask as alpha; masks copied
    obs = []
    frames, test_frames = [], []
    for i, n in enumerate(names):
        stem = Path(n).stem
        rgb = np.asarray(Image.open(images / n).convert("RGB"))
        lab = np.asarray(Image.open(Path(masks) / f"{stem}.png"))
        a = ((lab > 0) * 255).astype(np.uint8)
        Image.fromarray(np.concatenate([rgb * (a[..., None] > 0), a[..., None]], -1).astype(np.uint8)).save(
            tmp / "images" / f"{stem}.png")
        Image.fromarray(lab.astype(np.uint8)).save(tmp / "masks" / f"{stem}.png")
        c = cams[n]
        cam = Camera(c.fx, c.fy, c.cx, c.cy, c.width, c.height, c.c2w, name=stem)
        f = cam.to_nerf()
        f.update({"file_path": f"images/{stem}.png", "mask_path": f"masks/{stem}.png"})
        (test_frames if test_every and i % test_every == test_every - 1 else frames).append(f)
        obs.append(Observation(cam, lab))
    W, H = obs[0].camera.width, obs[0].camera.height
    if any((o.camera.width, o.camera.height) != (W, H) for o in obs):
        raise ValueError("preprocess: all images must have one size")

    progress(f"  body fit to {len(obs)} label masks ...")
    t0 = time.perf_counter()
    fit = fit_body(obs, fit_cfg or FitConfig())
    rep["seconds"]["body_fit"] = time.perf_counter() - t0
    inst = body_model().instance(fit.phenotype, fit.pose)
    (tmp / "body.json").write_text(json.dumps(inst.to_json()))
    fit_figure(fit, obs, tmp / "fit.png")
    rep["fit"] = {"phenotype": fit.phenotype, "pose": fit.pose, "residuals": fit.residuals}

    allv = inst.vertices
    tf = {"w": W, "h": H, "camera_model": "PINHOLE", "frames": frames, "test_frames": test_frames,
          "scene_center": (0.5 * (allv.min(0) + allv.max(0))).tolist(),
          "convention": "transform_matrix is OpenGL camera-to-world (x right, y up, z back); world Z up, metres, "
                        "subject facing -Y; pixel centres at +0.5"}
    (tmp / "transforms.json").write_text(json.dumps(tf, indent=1))
    (tmp / "labels.json").write_text(json.dumps({"labels": LABELS, "layers": {"inner": [1, 3], "outer": [2]}},
                                                indent=1))
    h = hashlib.sha256()
    for n in names:
        h.update((images / n).read_bytes())
    meta = {"format": 1, "kind": "capture", "hash": h.hexdigest()[:16], "source": str(images.resolve()),
            "views": {"train": len(frames), "test": len(test_frames)}}
    (tmp / "dataset.json").write_text(json.dumps(meta, indent=1))
    write_json(tmp / "preprocess.json", rep)
    commit(tmp, out, "capture")
    return rep


def evaluate_against_gt(dataset, gt) -> dict:
    """Camera and body-fit errors of a preprocessed capture against its GT (a synthetic dataset folder, or an
    'lgs-mi photos' folder: gt_transforms.json + gt_body.json). The fitted body is compared in the GT frame,
    mapped by the similarity that aligns the cameras (so the numbers are the fit's, not the frame's)."""
    from .colmap import camera_errors
    root, g = Path(dataset), Path(gt)
    tf = json.loads((root / "transforms.json").read_text())
    est = transforms_cameras(tf)
    est.update(transforms_cameras(tf, "test_frames"))
    gtf = g / ("gt_transforms.json" if (g / "gt_transforms.json").is_file() else "transforms.json")
    gtt = json.loads(gtf.read_text())
    gcams = transforms_cameras(gtt)
    if gtt.get("test_frames"):
        gcams.update(transforms_cameras(gtt, "test_frames"))
    cam = camera_errors(est, gcams)
    # absolute (no re-alignment): how well the frame itself was recovered
    names = sorted(set(est) & set(gcams))
    dist = np.median([np.linalg.norm(gcams[n].center - np.mean([gcams[m].center for m in names], 0)) for n in names])
    abs_ctr = float(np.median([np.linalg.norm(est[n].center - gcams[n].center) for n in names]) / dist)
    out = {"cameras": {k: v for k, v in cam.items() if k != "per_image"}, "frame_centre_rel_median": abs_ctr}
    lines = [f"cameras vs GT: {cam['images']} images, rotation {cam['rotation_deg_median']:.3f}° median / "
             f"{cam['rotation_deg_max']:.3f}° max, centre {100 * cam['centre_rel_median']:.2f} % / "
             f"{100 * cam['centre_rel_max']:.2f} %, wrong {len(cam['wrong'])}; body frame off by "
             f"{100 * abs_ctr:.2f} % of the camera distance"]
    gb = g / ("gt_body.json" if (g / "gt_body.json").is_file() else "body.json")
    if gb.is_file():
        from PIL import Image

        from ..body.fit import Observation, body_errors
        S = cam["similarity"]
        obs = [Observation(gcams[n], np.asarray(Image.open(root / "masks" / (Path(n).stem + ".png"))))
               for n in names[::2]]
        body = body_errors(json.loads((root / "body.json").read_text()), json.loads(gb.read_text()), obs,
                           (S["scale"], np.array(S["R"]), np.array(S["t"])))
        out["body"] = body
        lines.append(f"body fit vs GT: mean vertex error {body['vertex_error_mm']:.1f} mm (skin-visible "
                     f"{body['vertex_error_skin_visible_mm']:.1f} mm), joints {body['joint_error_mm']:.1f} mm, "
                     f"height {body['height_error_mm']:+.1f} mm")
    out["lines"] = lines
    return out
