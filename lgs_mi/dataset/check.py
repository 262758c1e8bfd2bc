"""``lgs-mi dataset --check DIR``: validate a dataset on disk, every frame and every file.

Files: ``transforms.json`` (``w``, ``h``, non-empty ``frames`` and ``test_frames``), ``labels.json`` (``labels``:
integer keys), ``dataset.json``; each is read and its fields named when they are wrong.

Per frame (train and test alike): ``file_path``, ``mask_path`` and ``transform_matrix`` present; the image decodes
fully (a truncated PNG fails here, not in training), has an alpha channel and the size in ``transforms.json``; the
mask decodes, is one channel of that size, holds only labels from ``labels.json`` and not only background, and
covers the image's alpha (IoU of alpha > 0.5 and mask > 0, at least ``MIN_ALPHA_IOU``); the camera is finite with
its principal point inside the image; a synthetic dataset's frames share one camera (the writer renders them all
with one rig), so a frame whose intrinsics differ from the others' is named; depth maps decode and match the size.

Cameras against the scene, per frame:
- a synthetic dataset (GT scan mesh): the scan's face centres, projected with the frame's camera, are held against
  the frame's depth map and mask. *Violations*: centres that land on background well inside it (all four
  neighbours background too) or in front of the depth map by more than 1.5 pixel footprints (and 4 mm): a correct
  camera leaves a few percent (edge pixels), a wrong pose a fifth or more (measured, ``docs/datasets.md``).
  *Agreement*: of the centres the depth map sees (within 4 mm), on pixels whose four neighbours carry the same
  label, the share that land on their own label; per frame at least ``1 − 4/W`` (capped at 0.95), over the whole
  dataset at least ``1 − 2/W`` (capped at 0.97) — a swapped label map falls to 0.6 or below at every resolution, a
  correct 32² dataset reaches 0.92 per frame and 0.967 over all.
- a capture (``dataset.json`` kind ``capture``, written by ``lgs-mi preprocess``) has no GT: its fitted body's
  vertices (``body.json``) must project onto the subject (mask > 0, grown by two pixels: label maps are
  centre-sampled and SfM cameras at 0.3–0.5° are 1–3 px off at 256²) in ≥ 95 % of the cases over all frames, and
  in ≥ 80 % per frame (a mirrored or misplaced frame lands far below).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..render.camera import Camera

MIN_ALPHA_IOU = 0.8
MAX_VIOLATIONS = 0.12
DEPTH_TOL = 0.004


def _json(root: Path, name: str):
    p = root / name
    if not p.is_file():
        raise ValueError(f"{root}: missing {name} (not an lgs-mi dataset, or an unfinished one)")
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{p}: not valid JSON ({e})") from None


def _read_meta(root: Path):
    tf = _json(root, "transforms.json")
    if not isinstance(tf, dict):
        raise ValueError(f"{root}/transforms.json: expected an object with w, h, frames, test_frames")
    for k in ("w", "h"):
        if isinstance(tf.get(k), bool) or not isinstance(tf.get(k), int) or tf[k] < 1:
            raise ValueError(f"{root}/transforms.json: '{k}' must be a positive integer, got {tf.get(k)!r}")
    for k in ("frames", "test_frames"):
        if not isinstance(tf.get(k), list) or not tf[k]:
            what = "training" if k == "frames" else "held-out (test)"
            raise ValueError(f"{root}/transforms.json: '{k}' must be a non-empty list of {what} frames "
                             f"(got {type(tf.get(k)).__name__}{'' if not isinstance(tf.get(k), list) else ', empty'})")
    lab = _json(root, "labels.json")
    if not isinstance(lab, dict) or not isinstance(lab.get("labels"), dict) or not lab["labels"]:
        raise ValueError(f"{root}/labels.json: needs 'labels', a mapping of mask values to names "
                         f"(e.g. {{\"0\": \"background\", \"1\": \"body\"}})")
    try:
        labels = {int(k) for k in lab["labels"]}
    except ValueError:
        raise ValueError(f"{root}/labels.json: 'labels' keys must be integer mask values, got "
                         f"{sorted(lab['labels'])}") from None
    meta = _json(root, "dataset.json")
    if not isinstance(meta, dict):
        raise ValueError(f"{root}/dataset.json: expected an object")
    return tf, labels, meta


def _image(p: Path):
    """(array, mode) of a fully decoded image, or an error string."""
    from PIL import Image
    if not p.is_file():
        return None, "missing"
    try:
        with Image.open(p) as im:
            im.load()
            mode = im.mode
            if mode == "P" and "transparency" in im.info:
                im = im.convert("RGBA")
            return np.asarray(im), mode
    except Exception as e:   # PIL raises several kinds for truncated or foreign files
        return None, f"cannot be decoded ({type(e).__name__}: {e}); truncated or not an image"


def _frame(root: Path, split: str, i: int, f, W: int, H: int, labels: set, need_depth: bool):
    """(problems, record) of one frame; record holds the camera, mask and depth when they loaded."""
    name = f"{split} frame {i}"
    if not isinstance(f, dict):
        return [f"{name}: not an object"], None
    for k in ("file_path", "mask_path", "transform_matrix"):
        if k not in f:
            return [f"{name}: no '{k}'"], None
    name = f"{split} frame {i} ({f['file_path']})"
    probs = []
    try:
        cam = Camera.from_nerf(f, {"w": W, "h": H})
        if not (np.isfinite(cam.c2w).all() and all(np.isfinite(v) and v > 0 for v in (cam.fx, cam.fy))):
            raise ValueError("focal length or transform_matrix not finite and positive")
        if not (0 < cam.cx < cam.width and 0 < cam.cy < cam.height):
            raise ValueError(f"principal point ({cam.cx:g}, {cam.cy:g}) outside the {cam.width}x{cam.height} image")
        if (cam.width, cam.height) != (W, H):
            raise ValueError(f"frame size {cam.width}x{cam.height}, but transforms.json says {W}x{H}")
    except (ValueError, TypeError) as e:
        return [f"{name}: camera: {e}"], None
    img, mode = _image(root / f["file_path"])
    if img is None:
        probs.append(f"{name}: image {f['file_path']} {mode}")
    elif img.shape[:2] != (H, W):
        probs.append(f"{name}: image size {img.shape[1]}x{img.shape[0]}, expected {W}x{H}")
    elif img.ndim != 3 or img.shape[2] not in (2, 4):
        probs.append(f"{name}: image has no alpha channel (mode {mode}); lgs-mi images are RGBA, alpha = the "
                     f"subject's coverage")
    mask, mmode = _image(root / f["mask_path"])
    if mask is None:
        probs.append(f"{name}: mask {f['mask_path']} {mmode}")
    elif mask.ndim != 2 or mask.shape != (H, W):
        probs.append(f"{name}: mask {f['mask_path']} must be one channel of {W}x{H}, got shape {mask.shape} "
                     f"(mode {mmode})")
        mask = None
    else:
        vals = set(np.unique(mask).tolist())
        if not vals <= labels:
            probs.append(f"{name}: mask {f['mask_path']} has labels {sorted(vals - labels)} not in labels.json")
        if not (mask > 0).any():
            probs.append(f"{name}: mask {f['mask_path']} is all background")
        elif img is not None and img.ndim == 3 and img.shape[2] in (2, 4) and img.shape[:2] == (H, W):
            a, m = img[..., -1] > 127, mask > 0
            iou = (a & m).sum() / max((a | m).sum(), 1)
            if iou < MIN_ALPHA_IOU:
                probs.append(f"{name}: the mask and the image's alpha disagree (IoU {iou:.2f} < {MIN_ALPHA_IOU}): "
                             f"a mask of another frame, or another subject")
    depth = None
    if "depth_path" in f or need_depth:
        p = root / f.get("depth_path", "")
        if "depth_path" not in f:
            probs.append(f"{name}: no 'depth_path' (a synthetic dataset has one per frame)")
        elif not p.is_file():
            probs.append(f"{name}: depth {f['depth_path']} missing")
        else:
            try:
                with np.load(p, allow_pickle=False) as z:
                    depth = np.asarray(z["depth"])
                if depth.shape != (H, W) or not np.isfinite(depth).all():
                    probs.append(f"{name}: depth {f['depth_path']} must be finite and {H}x{W}, got {depth.shape}")
                    depth = None
            except Exception as e:
                probs.append(f"{name}: depth {f['depth_path']} cannot be read ({type(e).__name__}: {e})")
                depth = None
    return probs, {"name": name, "frame": f, "camera": cam, "mask": mask, "depth": depth}


def agreement_thresholds(width: int) -> tuple:
    """(per-frame, whole-dataset) minimum label agreement of the convention check at this image width."""
    return min(0.95, 1.0 - 4.0 / width), min(0.97, 1.0 - 2.0 / width)


def check_dataset(path) -> dict:
    """Check every file and frame of the dataset at ``path``; returns ``{"ok", "problems", ...}``. Unreadable
    top-level files raise ValueError naming the file and the field."""
    root = Path(path)
    if not root.is_dir():
        raise ValueError(f"{root}: not a folder (a dataset is a folder with transforms.json, labels.json, ...)")
    tf, labels, meta = _read_meta(root)
    capture = meta.get("kind") == "capture"
    W, H = int(tf["w"]), int(tf["h"])
    problems, records = [], []
    entries = [("train", i, f) for i, f in enumerate(tf["frames"])] + \
              [("test", i, f) for i, f in enumerate(tf["test_frames"])]
    has_gt = not capture and (root / "gt/meshes/posed/scan.ply").is_file()
    # the scene test runs frame by frame, so no frame's mask and depth are kept (a 1024² dataset would hold ~1 GB)
    scene = (_BodyCheck(root) if (root / "body.json").is_file() else None) if capture else \
        (_ConventionCheck(root, W) if has_gt else None)
    seen = set()
    for split, i, f in entries:
        p, rec = _frame(root, split, i, f, W, H, labels, need_depth=has_gt)
        problems += p
        if rec is not None:
            if rec["mask"] is not None:
                seen |= set(np.unique(rec["mask"]).tolist())
                if scene is not None:
                    problems += scene.frame(rec)
            rec["mask"] = rec["depth"] = None
            records.append(rec)
            if split == "test" and not capture and not (root / "gt" / "body" / Path(f["file_path"]).name).is_file():
                problems.append(f"{rec['name']}: missing gt/body/{Path(f['file_path']).name}")
    if not capture:
        problems += _shared_camera(records)
    out = {"frames": len(entries), "size": [W, H], "labels_seen": sorted(seen)}
    if scene is not None:
        res = scene.result()
        problems += res.pop("problems")
        out["body_check" if capture else "convention_check"] = res
    elif capture:
        problems.append("missing body.json (a capture needs the fitted body)")
        out["body_check"] = None
    else:
        problems.append("missing gt/meshes/posed/scan.ply (camera convention check not run)")
        out["convention_check"] = None
    return {"ok": not problems, "problems": problems, **out}


def _shared_camera(records) -> list:
    """The frames whose intrinsics differ from the dataset's shared camera (the most common one)."""
    keys = [tuple(round(v, 4) for v in (r["camera"].fx, r["camera"].fy, r["camera"].cx, r["camera"].cy))
            for r in records]
    if not keys:
        return []
    vals, counts = np.unique(np.array(keys), axis=0, return_counts=True)
    shared = tuple(float(x) for x in vals[np.argmax(counts)])
    return [f"{r['name']}: intrinsics fx, fy, cx, cy = {k} differ from the dataset's shared camera {shared}"
            for r, k in zip(records, keys) if k != shared]


def _pixels(cam, points):
    """(x, y, z, inside) of points projected by ``cam``: integer pixel, camera depth, in front and in the image."""
    uv, z = cam.project(points)
    x, y = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    return x, y, z, (z > 0) & (x >= 0) & (x < cam.width) & (y >= 0) & (y < cam.height)


class _ConventionCheck:
    """A synthetic dataset's cameras against its GT scan, one frame at a time (module docstring)."""

    def __init__(self, root: Path, W: int):
        import trimesh
        mesh = trimesh.load(root / "gt/meshes/posed/scan.ply", process=False)
        self.flab = np.load(root / "gt/meshes/posed/scan.labels.npz")["face_labels"]
        v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        self.centres = v[f].mean(1)
        self.W = W
        self.per_frame_min, self.overall_min = agreement_thresholds(W)
        self.rows, self.good, self.total = [], 0, 0

    def frame(self, r) -> list:
        mask, depth, cam = r["mask"], r["depth"], r["camera"]
        if depth is None:
            return []
        x, y, z, inside = _pixels(cam, self.centres)
        xi, yi, zi = x[inside], y[inside], z[inside]
        interior = np.ones(mask.shape, bool)
        bg, fg = mask == 0, mask > 0
        ibg, ifg = bg.copy(), fg.copy()
        for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            interior &= mask == np.roll(mask, (dy, dx), (0, 1))
            ibg &= np.roll(bg, (dy, dx), (0, 1))
            ifg &= np.roll(fg, (dy, dx), (0, 1))
        d = depth[yi, xi]
        # violations: on background well inside it, or in front of the depth map (what a correct camera cannot do)
        front = ifg[yi, xi] & (d > 0) & (zi < d - np.maximum(DEPTH_TOL, 1.5 * zi / cam.fx))
        viol = float((ibg[yi, xi] | front).sum() / max(len(zi), 1))
        # agreement: visible (the depth map agrees within 4 mm) and on a label interior
        vis = (np.abs(d - zi) < DEPTH_TOL) & interior[yi, xi]
        tot = int(vis.sum())
        good = int((mask[yi, xi][vis] == self.flab[inside][vis]).sum())
        frac = good / max(tot, 1)
        self.good += good
        self.total += tot
        self.rows.append({"frame": r["name"], "violations": viol, "agreement": frac, "visible_face_centres": tot})
        if viol > MAX_VIOLATIONS:
            return [f"{r['name']}: camera disagrees with the scene: {viol:.2f} of the GT face centres land on "
                    f"background or in front of the depth map (at most {MAX_VIOLATIONS}): a wrong pose or intrinsics"]
        if tot and frac < self.per_frame_min:
            return [f"{r['name']}: only {frac:.3f} of the visible GT face centres land on their own label (need "
                    f"{self.per_frame_min:.3f} at {self.W}²): mask labels swapped or misplaced"]
        return []

    def result(self) -> dict:
        fraction = self.good / max(self.total, 1)
        problems = []
        if self.rows and fraction < self.overall_min:
            problems.append(f"camera convention check: only {fraction:.3f} of visible GT face centres land on their "
                            f"own label over all frames (need {self.overall_min:.3f} at {self.W}²)")
        return {"views": len(self.rows), "visible_face_centres": self.total, "fraction": fraction,
                "problems": problems, "worst_violations": max((x["violations"] for x in self.rows), default=0.0),
                "worst_agreement": min((x["agreement"] for x in self.rows), default=1.0),
                "thresholds": {"violations": MAX_VIOLATIONS, "agreement_per_frame": self.per_frame_min,
                               "agreement_overall": self.overall_min}}


class _BodyCheck:
    """A capture's cameras against its fitted body, one frame at a time (module docstring)."""

    def __init__(self, root: Path):
        from ..body import body_model
        body = _json(root, "body.json")
        try:
            self.v = body_model().instance(body["phenotype"], body["pose"]).vertices
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{root}/body.json: needs 'phenotype' and 'pose' of the body model ({e})") from None
        self.good = self.total = self.views = 0
        self.worst = 1.0

    def frame(self, r) -> list:
        from scipy.ndimage import binary_dilation
        cam, v = r["camera"], self.v
        subject = binary_dilation(r["mask"] > 0, np.ones((5, 5), bool))
        x, y, z, inside = _pixels(cam, v)
        g = int(subject[y[inside], x[inside]].sum())
        self.views += 1
        self.total += len(v)
        self.good += g
        self.worst = min(self.worst, g / len(v))
        if g / len(v) < 0.8:
            return [f"{r['name']}: only {g / len(v):.3f} of the fitted body's vertices project onto the subject "
                    f"(need 0.8 per frame): this frame's camera and the body disagree"]
        return []

    def result(self) -> dict:
        fraction = self.good / max(self.total, 1)
        problems = []
        if fraction < 0.95:
            problems.append(f"body check: only {fraction:.3f} of the fitted body's vertices project onto the subject "
                            f"(need 0.95): body and cameras disagree")
        return {"views": self.views, "vertices": self.total, "fraction": fraction, "worst_frame": self.worst,
                "problems": problems}
