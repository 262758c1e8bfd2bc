"""``lgs-mi dataset --check DIR``: validate a dataset on disk.

Checks: the files the format lists exist; every image and mask has the size in ``transforms.json``; mask values
are all declared in ``labels.json``; depth maps match; and the camera convention check — face centres of the GT
scan mesh, projected with each frame's camera and kept where their depth agrees with the depth map (visible),
must land on their own label in the mask (≥ 97 % of them), counted on pixels away from label edges.
A capture (``dataset.json`` kind ``capture``, written by ``lgs-mi preprocess``) has no GT: instead of the GT
checks, the vertices of its fitted body (``body.json``) must project onto the subject (mask > 0, grown by two
pixels: label maps are centre-sampled, and SfM cameras at 0.3–0.5° are 1–3 px off at 256²) in ≥ 95 % of the cases
over the checked views (measured: 0.998 for 72 COLMAP views at 512², 0.960 for 24 views at 256²; a mirrored
or misplaced frame lands far below).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..render.camera import Camera


def check_dataset(path, views: int = 12, min_agreement: float = 0.97) -> dict:
    from PIL import Image
    root = Path(path)
    problems = []
    need = ["transforms.json", "labels.json", "dataset.json"]
    for n in need:
        if not (root / n).is_file():
            raise ValueError(f"{root}: missing {n} (not an lgs-mi dataset, or an unfinished one)")
    try:
        tf = json.loads((root / "transforms.json").read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{root}/transforms.json: not valid JSON ({e})") from None
    missing = [k for k in ("w", "h", "frames") if k not in tf]
    if missing:
        raise ValueError(f"{root}/transforms.json: missing {missing}")
    labels = {int(k) for k in json.loads((root / "labels.json").read_text())["labels"]}
    capture = json.loads((root / "dataset.json").read_text()).get("kind") == "capture"
    W, H = int(tf["w"]), int(tf["h"])
    frames = [("train", f) for f in tf.get("frames", [])] + [("test", f) for f in tf.get("test_frames", [])]
    if not frames:
        raise ValueError(f"{root}/transforms.json: no frames")
    seen_labels = set()
    for split, f in frames:
        for key in ("file_path", "mask_path"):
            p = root / f[key]
            if not p.is_file():
                problems.append(f"missing {f[key]}")
                continue
            im = Image.open(p)
            if im.size != (W, H):
                problems.append(f"{f[key]}: size {im.size}, expected {(W, H)}")
            if key == "mask_path":
                vals = set(np.unique(np.asarray(im)).tolist())
                seen_labels |= vals
                if not vals <= labels:
                    problems.append(f"{f[key]}: unknown labels {sorted(vals - labels)}")
        if "depth_path" in f:
            p = root / f["depth_path"]
            if not p.is_file():
                problems.append(f"missing {f['depth_path']}")
            elif np.load(p)["depth"].shape != (H, W):
                problems.append(f"{f['depth_path']}: wrong shape")
        if split == "test" and not capture and not (root / "gt" / "body" / Path(f["file_path"]).name).is_file():
            problems.append(f"missing gt/body/{Path(f['file_path']).name}")
    if capture:
        agreement = _body_check(root, frames, views)
        if agreement is None:
            problems.append("missing body.json (a capture needs the fitted body)")
        elif agreement["fraction"] < 0.95:
            problems.append(f"body check: only {agreement['fraction']:.3f} of the fitted body's vertices project "
                            f"onto the subject (need 0.95): body and cameras disagree")
        return {"ok": not problems, "problems": problems, "frames": len(frames), "size": [W, H],
                "labels_seen": sorted(seen_labels), "body_check": agreement}
    agreement = _convention_check(root, frames, views) if (root / "gt/meshes/posed/scan.ply").is_file() else None
    if agreement is None:
        problems.append("missing gt/meshes/posed/scan.ply (camera convention check not run)")
    elif agreement["fraction"] < min_agreement:
        problems.append(f"camera convention check: only {agreement['fraction']:.3f} of visible GT face centres "
                        f"land on their own label (need {min_agreement})")
    return {"ok": not problems, "problems": problems, "frames": len(frames), "size": [W, H],
            "labels_seen": sorted(seen_labels), "convention_check": agreement}


def _body_check(root: Path, frames, views: int):
    from PIL import Image

    from ..body import body_model
    if not (root / "body.json").is_file():
        return None
    body = json.loads((root / "body.json").read_text())
    v = body_model().instance(body["phenotype"], body["pose"]).vertices
    pick = np.linspace(0, len(frames) - 1, min(views, len(frames))).astype(int)
    good = total = 0
    for i in pick:
        _, fr = frames[i]
        cam = Camera.from_nerf(fr, {"w": fr.get("w"), "h": fr.get("h")})
        from scipy.ndimage import binary_dilation
        subject = binary_dilation(np.asarray(Image.open(root / fr["mask_path"])) > 0, np.ones((5, 5), bool))
        uv, z = cam.project(v)
        x, y = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inside = (z > 0) & (x >= 0) & (x < cam.width) & (y >= 0) & (y < cam.height)
        total += len(v)
        good += int(subject[y[inside], x[inside]].sum())
    return {"views": len(pick), "vertices": total, "fraction": good / max(total, 1)}


def _convention_check(root: Path, frames, views: int) -> dict:
    import trimesh
    from PIL import Image
    mesh = trimesh.load(root / "gt/meshes/posed/scan.ply", process=False)
    flab = np.load(root / "gt/meshes/posed/scan.labels.npz")["face_labels"]
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    centres = v[f].mean(1)
    pick = np.linspace(0, len(frames) - 1, min(views, len(frames))).astype(int)
    good = total = 0
    for i in pick:
        split, fr = frames[i]
        cam = Camera.from_nerf(fr, {"w": fr.get("w"), "h": fr.get("h")})
        mask = np.asarray(Image.open(root / fr["mask_path"]))
        depth = np.load(root / fr["depth_path"])["depth"]
        uv, z = cam.project(centres)
        x, y = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inside = (z > 0) & (x >= 0) & (x < cam.width) & (y >= 0) & (y < cam.height)
        xi, yi = x[inside], y[inside]
        # visible: the depth map agrees within 4 mm (less than a garment's offset, so a face hidden under a
        # garment is not taken for visible); counted only on pixels whose four neighbours carry the same label,
        # so label edges and silhouettes do not decide the check
        tol = 0.004
        interior = np.ones(mask.shape, bool)
        for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            interior &= mask == np.roll(mask, (dy, dx), (0, 1))
        vis = (np.abs(depth[yi, xi] - z[inside]) < tol) & interior[yi, xi]
        total += int(vis.sum())
        good += int((mask[yi, xi][vis] == flab[inside][vis]).sum())
    return {"views": len(pick), "visible_face_centres": total, "fraction": good / max(total, 1)}
