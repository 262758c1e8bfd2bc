"""A synthetic dataset's views as a capture would give them: RGB photos and label masks, cameras and body withheld
(the test bench of ``lgs-mi preprocess``, issue 5).

Backgrounds: ``white`` (the subject alone, as the dataset renders it) or ``room``, a static textured room (a closed
cylinder of radius 4.5 m around the subject, multi-octave value noise (8–512 cells around, amplitude ×0.8 per octave) mixing a beige and a blue base,
rendered unlit by Mitsuba from the same camera) under the subject, composited exactly with the subject's
coverage in linear RGB. A real capture has such a background; ``docs/sources.md`` §3 records that it,
not the subject, carries the registration (0.02° against 0.4° on a white background at 512²).
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from ..render.camera import Camera
from ..scan.textures import srgb_to_linear


def _noise_texture(h: int, w: int, seed: int) -> np.ndarray:
    """Tileable-in-u multi-octave value noise, (h, w, 3) linear RGB, ±18 % around two base colours."""
    from scipy.ndimage import zoom
    rng = np.random.default_rng(seed)
    acc = np.zeros((h, w))
    amp, total = 1.0, 0.0
    for cells in (8, 16, 32, 64, 128, 256, 512):
        g = rng.random((max(2, cells // 2), cells))
        g = np.concatenate([g, g[:, :1]], 1)           # wrap around the cylinder
        up = zoom(g, (h / g.shape[0], (w + w / cells) / g.shape[1]), order=1)[:h, :w]
        acc += amp * up
        total += amp
        amp *= 0.8
    acc = acc / total
    acc = (acc - acc.mean()) / (acc.std() + 1e-9)
    base_a, base_b = np.array([0.55, 0.48, 0.38]), np.array([0.30, 0.36, 0.48])
    mix = np.clip(0.5 + 0.35 * acc, 0, 1)[..., None]
    col = base_a * mix + base_b * (1 - mix)
    return np.clip(col * (1 + 0.18 * np.clip(acc, -2.5, 2.5)[..., None] / 2.5), 0, 1)


def room_mesh(center, radius: float = 4.5, half_height: float = 4.5, seed: int = 0, segments: int = 256):
    """Closed cylinder (wall + caps) around ``center`` with a noise texture."""
    from ..scan.mesh import TexturedMesh
    c = np.asarray(center, np.float64)
    u = np.linspace(0, 1, segments + 1)
    zs = np.linspace(-1, 1, 65)
    ang = 2 * np.pi * u
    V, UV, F = [], [], []
    for zi, z in enumerate(zs):
        for a, uu in zip(ang, u):
            V.append(c + [radius * np.cos(a), radius * np.sin(a), half_height * z])
            UV.append([uu, 0.5 + 0.5 * z])
    cols = segments + 1
    for zi in range(len(zs) - 1):
        for j in range(segments):
            a0, a1, b0, b1 = zi * cols + j, zi * cols + j + 1, (zi + 1) * cols + j, (zi + 1) * cols + j + 1
            F += [[a0, a1, b1], [a0, b1, b0]]
    # caps: fans to a centre vertex, textured by planar coordinates
    for sgn in (-1, 1):
        ci = len(V)
        V.append(c + [0, 0, sgn * half_height])
        UV.append([0.5, 0.5])
        ring0 = len(V)
        for a in ang[:-1]:
            V.append(c + [radius * np.cos(a), radius * np.sin(a), sgn * half_height])
            UV.append([0.5 + 0.45 * np.cos(a), 0.5 + 0.45 * np.sin(a)])
        for j in range(segments):
            F.append([ci, ring0 + j, ring0 + (j + 1) % segments])
    F = np.array(F)
    tex = _noise_texture(1024, 2048, seed)
    return TexturedMesh("room", np.array(V), F, 0, uv=np.array(UV), face_uv=F.copy(), texture=tex)


def export_photos(dataset, out_dir, background: str = "room", split: str = "train", seed: int = 0,
                  progress=None, force: bool = False) -> dict:
    """Write ``images/`` (RGB PNG), ``masks/`` (the dataset's label maps), ``gt_transforms.json`` and
    ``gt_body.json`` (the withheld GT cameras and body, for evaluation only) into ``out_dir``; returns a summary."""
    from PIL import Image

    from ..report import save_png
    from .writer import linear_to_srgb
    root, out = Path(dataset), Path(out_dir)
    if background not in ("white", "room"):
        raise ValueError(f"background must be 'white' or 'room', got {background!r}")
    tf = json.loads((root / "transforms.json").read_text())
    frames = tf["frames"] if split == "train" else tf["test_frames"]
    from ..outputs import check_target, commit, staging
    check_target(out, "photos", force)
    tmp = staging(out, "photos")
    (tmp / "images").mkdir(parents=True)
    (tmp / "masks").mkdir()
    room = None
    if background == "room":
        from .mitsuba_gt import GTScene
        room = GTScene([room_mesh(tf.get("scene_center", [0, 0, 1]), seed=seed)])
    for i, f in enumerate(frames):
        cam = Camera.from_nerf(f, {"w": tf["w"], "h": tf["h"]}, name=Path(f["file_path"]).stem)
        rgba = np.asarray(Image.open(root / f["file_path"]).convert("RGBA"), np.float64) / 255.0
        a = rgba[..., 3:]
        lin = srgb_to_linear(rgba[..., :3]) * a
        bg = np.ones_like(lin) if room is None else room.render(cam, 2, "albedo").rgb
        save_png(tmp / "images" / f"{cam.name}.png", linear_to_srgb(lin + (1 - a) * bg))
        shutil.copy(root / f["mask_path"], tmp / "masks" / f"{cam.name}.png")
        if progress:
            progress(i + 1, len(frames))
    gt = {k: v for k, v in tf.items() if k not in ("frames", "test_frames")}
    gt["frames"] = [{**f, "file_path": f"images/{Path(f['file_path']).name}",
                     "mask_path": f"masks/{Path(f['file_path']).name}"} for f in frames]
    (tmp / "gt_transforms.json").write_text(json.dumps(gt, indent=1))
    (tmp / "labels.json").write_text((root / "labels.json").read_text())
    if (root / "body.json").is_file():
        shutil.copy(root / "body.json", tmp / "gt_body.json")     # withheld from preprocess; evaluation only
    commit(tmp, out, "photos")
    return {"images": len(frames), "background": background, "resolution": [tf["w"], tf["h"]]}


def gt_cameras(photos_dir) -> dict:
    """{image file name: Camera} from an export's ``gt_transforms.json``."""
    tf = json.loads((Path(photos_dir) / "gt_transforms.json").read_text())
    return {Path(f["file_path"]).name: Camera.from_nerf(f, {"w": tf["w"], "h": tf["h"]},
                                                        name=Path(f["file_path"]).stem) for f in tf["frames"]}
