"""Training data from a dataset folder (DESIGN §5): cameras, images, masks, the body."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..render.camera import Camera


@dataclass
class View:
    camera: Camera
    rgb: np.ndarray      # (H,W,3) sRGB values in [0,1]
    alpha: np.ndarray    # (H,W,1)
    labels: np.ndarray   # (H,W) uint8
    name: str            # the dataset's frame: its camera correction, its scores
    key: str = ""        # what caches of per-view tensors are keyed by ('' = name; a strided view's own)
    source: "View | None" = field(default=None, repr=False)   # a strided view: the view it takes pixels of ...
    window: tuple = (1, 0, 0)                                 # ... (stride, x0, y0)

    def __post_init__(self):
        self.key = self.key or self.name

    def take(self, a: np.ndarray) -> np.ndarray:
        """An (H, W, ...) array of ``source`` at this view's pixels; ``a`` itself for a view of the dataset."""
        return a if self.source is None else _pixels(a, self.window, self.camera)

    def strided(self, stride: int, x0: int, y0: int) -> "View":
        """Every ``stride``-th pixel from (x0, y0) of this view: its camera (``Camera.strided``, the same rays)
        and its images at those pixels (the dataset's own pixels, not a resampled image); a size that ``stride``
        does not divide leaves the last columns or rows out."""
        cam, window = self.camera.strided(stride, x0, y0), (int(stride), int(x0), int(y0))
        px = lambda a: _pixels(a, window, cam)
        return View(cam, px(self.rgb), px(self.alpha), px(self.labels), self.name, f"{self.key}@{stride}:{x0},{y0}",
                    self, window)


def _pixels(a: np.ndarray, window: tuple, camera: Camera) -> np.ndarray:
    """Pixels (x0 + s·i, y0 + s·j) of an (H, W, ...) array, (s, x0, y0) = ``window``, i, j within ``camera``."""
    s, x0, y0 = window
    return np.ascontiguousarray(a[y0:y0 + s * camera.height:s, x0:x0 + s * camera.width:s])


MIN_STRIDED_PX = 16     # a strided view keeps at least this many pixels on each side (D-SSIM's windows, normals)


def stride_of(width: int, stride_width: int) -> int:
    """The stride that leaves a view ``width`` pixels wide at most ``stride_width`` wide (1: none; 0 = off)."""
    return -(-int(width) // int(stride_width)) if stride_width else 1


def check_stride(views, stride_width: int, then: int = 1, setting: str = "") -> None:
    """Refuse ``setting`` where training views strided for ``stride_width`` (``stride_of``), then every ``then``-th
    pixel of that, keep fewer than ``MIN_STRIDED_PX`` pixels on a side."""
    for v in views:
        k = stride_of(v.camera.width, stride_width)
        w, h = v.camera.width // k // then, v.camera.height // k // then
        if k * then > 1 and min(w, h) < MIN_STRIDED_PX:
            raise ValueError(f"{setting}: training view {v.name} ({v.camera.width}×{v.camera.height}) would be "
                             f"rendered on {w}×{h} pixels (stride {k * then}), fewer than {MIN_STRIDED_PX} on a "
                             f"side; use a stride that leaves more")


def _scaled(cam: Camera, s: float) -> Camera:
    if s == 1.0:
        return cam
    w, h = int(round(cam.width * s)), int(round(cam.height * s))
    return Camera(cam.fx * w / cam.width, cam.fy * h / cam.height, cam.cx * w / cam.width, cam.cy * h / cam.height,
                  w, h, cam.c2w, name=cam.name)


def load_views(root: Path, split: str, scale: float = 1.0, limit: int | None = None) -> list:
    from PIL import Image
    tf = json.loads((root / "transforms.json").read_text())
    frames = tf["frames"] if split == "train" else tf["test_frames"]
    if limit:
        frames = [frames[i] for i in np.linspace(0, len(frames) - 1, min(limit, len(frames))).astype(int)]
    views = []
    for f in frames:
        cam = _scaled(Camera.from_nerf(f, {"w": tf["w"], "h": tf["h"]}, name=Path(f["file_path"]).stem), scale)
        im = Image.open(root / f["file_path"]).convert("RGBA")
        mk = Image.open(root / f["mask_path"])
        if scale != 1.0:
            im = im.resize((cam.width, cam.height), Image.BOX)
            mk = mk.resize((cam.width, cam.height), Image.NEAREST)
        a = np.asarray(im, dtype=np.float32) / 255.0
        views.append(View(cam, a[..., :3], a[..., 3:], np.asarray(mk), cam.name))
    return views


def load_dataset(path, scale: float = 1.0, test_limit: int | None = None, check: bool = True):
    """(train views, test views, body dict, dataset meta); a dataset that fails the check is refused."""
    root = Path(path)
    if check:
        from ..dataset.check import check_dataset
        r = check_dataset(root)
        if not r["ok"]:
            raise ValueError(f"{root}: fails 'lgs-mi dataset --check': " + "; ".join(r["problems"][:5]))
    if not (root / "body.json").is_file():
        raise ValueError(f"{root}: missing body.json (body model parameters); run 'lgs-mi preprocess' or give one")
    body = json.loads((root / "body.json").read_text())
    meta = json.loads((root / "dataset.json").read_text()) if (root / "dataset.json").is_file() else {}
    return load_views(root, "train", scale), load_views(root, "test", scale, test_limit), body, meta
