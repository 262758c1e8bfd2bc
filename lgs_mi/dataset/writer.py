"""Write a synthetic multi-view dataset of a LayeredScan in the on-disk format of DESIGN §5.

```
transforms.json            NeRF/instant-ngp cameras (OpenGL c2w): "frames" (train) and "test_frames"
images/{split}_NNN.png     RGBA, sRGB 8-bit (colour un-premultiplied, alpha = pixel coverage)
masks/{split}_NNN.png      label maps (labels.json), centre-sampled
gt/depth/{split}_NNN.npz   camera-space z (float32, 0 = background); gt/normal/ world normals (float32)
gt/body/test_NNN.png       the inner layer alone (body + inner garments, including what the outer hides)
gt/garment/test_NNN.png    the outer garment alone
gt/meshes/posed/, canonical/   scan.ply (combined, per-face labels) and each layer alone
body.json                  body model parameters; labels.json; dataset.json (what produced it)
contact_sheet.png          every 6th view with its mask
```
The dataset is written into ``<dir>.partial`` and renamed when complete, so a folder that looks finished is.
"""
from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np

from ..report import save_png
from ..scan.layered import LABELS, LAYERS, LayeredScan
from .mitsuba_gt import GTScene
from ..outputs import commit, staging
from .rig import RigConfig, framing, sphere_views

FORMAT_VERSION = 1
LABEL_COLOURS = np.array([[0, 0, 0], [230, 190, 160], [60, 200, 80], [70, 110, 230], [220, 200, 40]]) / 255.0


def linear_to_srgb(x):
    x = np.clip(x, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def rgba(view) -> np.ndarray:
    a = view.alpha[..., None]
    rgb = np.where(a > 0, view.rgb / np.maximum(a, 1e-6), 0.0)
    return np.concatenate([linear_to_srgb(rgb), a], -1)


def spec_hash(spec: dict, rig: RigConfig, shading: str) -> str:
    blob = json.dumps({"spec": spec, "rig": rig.__dict__, "shading": shading, "v": FORMAT_VERSION},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def prepare_output(out: Path, digest: str, force: bool) -> None:
    """Refuse, before any work, to write this dataset into ``out`` (``outputs.check_target``: the same dataset is
    rewritten, a different lgs-mi dataset only with ``force``, anything else never)."""
    from ..outputs import check_target, kind_of
    same = False
    if out.is_dir() and kind_of(out) == "dataset" and (out / "dataset.json").is_file():
        try:
            same = json.loads((out / "dataset.json").read_text()).get("hash") == digest
        except ValueError:
            same = False
    check_target(out, "dataset", force, same=same)


def write_dataset(scan: LayeredScan, out_dir, rig: RigConfig, *, shading: str = "lit", force: bool = False,
                  spp_side: int = 3, progress=True) -> dict:
    from PIL import Image
    out = Path(out_dir)
    digest = spec_hash(scan.spec, rig, shading)
    prepare_output(out, digest, force)
    tmp = staging(out, "dataset")
    for sub in ("images", "masks", "gt/depth", "gt/normal", "gt/body", "gt/garment", "gt/meshes"):
        (tmp / sub).mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    center, radius = framing([m.vertices for m in scan.meshes()])
    cams = {s: sphere_views(center, radius, rig, s) for s in ("train", "test")}
    full = GTScene(scan.combined_meshes())
    inner = GTScene(scan.layer_meshes("inner"))
    outer_meshes = scan.layer_meshes("outer")
    outer = GTScene(outer_meshes) if outer_meshes else None
    frames = {"train": [], "test": []}
    from ..report import progress_bar
    bar = progress_bar(sum(len(c) for c in cams.values()), desc="rendering", unit="view") if progress else None
    sheet = []
    for split, cl in cams.items():
        for cam in cl:
            v = full.render(cam, spp_side, shading, background=(0.0, 0.0, 0.0))
            name = cam.name
            save_png(tmp / "images" / f"{name}.png", rgba(v))
            Image.fromarray(v.labels).save(tmp / "masks" / f"{name}.png")
            np.savez_compressed(tmp / "gt" / "depth" / f"{name}.npz", depth=v.depth)
            np.savez_compressed(tmp / "gt" / "normal" / f"{name}.npz", normal=v.normal)
            if split == "test":
                save_png(tmp / "gt" / "body" / f"{name}.png",
                         rgba(inner.render(cam, spp_side, shading, background=(0.0, 0.0, 0.0))))
                if outer is not None:
                    save_png(tmp / "gt" / "garment" / f"{name}.png",
                             rgba(outer.render(cam, spp_side, shading, background=(0.0, 0.0, 0.0))))
            f = cam.to_nerf()
            f.update({"file_path": f"images/{name}.png", "mask_path": f"masks/{name}.png",
                      "depth_path": f"gt/depth/{name}.npz", "normal_path": f"gt/normal/{name}.npz"})
            frames[split].append(f)
            if len(frames[split]) % 6 == 1:
                sheet.append((linear_to_srgb(v.rgb + (1 - v.alpha[..., None])), LABEL_COLOURS[v.labels]))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    # meshes: posed and canonical
    scan.export(tmp / "gt" / "meshes" / "posed")
    canon = canonical_scan(scan)
    if canon is not None:
        canon.export(tmp / "gt" / "meshes" / "canonical")
    W = H = rig.resolution
    transforms = {"w": W, "h": H, "camera_model": "PINHOLE", "frames": frames["train"], "test_frames": frames["test"],
                  "scene_center": center.tolist(), "scene_radius": radius,
                  "convention": "transform_matrix is OpenGL camera-to-world (x right, y up, z back); world Z up, "
                                "metres, subject facing -Y; pixel centres at +0.5"}
    (tmp / "transforms.json").write_text(json.dumps(transforms, indent=1))
    (tmp / "labels.json").write_text(json.dumps({"labels": {str(k): v for k, v in LABELS.items()},
                                                 "layers": LAYERS}, indent=1))
    if scan.body_instance is not None:
        (tmp / "body.json").write_text(json.dumps(scan.body_instance.to_json()))
    save_png(tmp / "contact_sheet.png", _contact_sheet(sheet))
    meta = {"format": FORMAT_VERSION, "hash": digest, "scene": scan.name, "spec": scan.spec, "rig": rig.__dict__,
            "shading": shading, "spp": spp_side ** 2, "views": {k: len(v) for k, v in frames.items()},
            "checks": scan.checks, "seconds": time.perf_counter() - t0}
    (tmp / "dataset.json").write_text(json.dumps(meta, indent=1, default=str))
    commit(tmp, out, "dataset")
    return meta


def canonical_scan(scan: LayeredScan):
    """The scan re-posed into the canonical pose (same phenotype), or None without a body model instance."""
    if scan.body_instance is None:
        return None
    from ..body import body_model
    b = body_model().instance(scan.body_instance.phenotype, "canonical")
    ms = []
    for m in scan.meshes():
        rest = m.meta.get("rest_vertices")
        if rest is None or m.weights is None:
            return None
        ms.append(m.with_vertices(b.skin(rest, m.weights)))
    return LayeredScan(scan.name, ms[0], ms[1:], b, scan.spec, scan.checks)


def _contact_sheet(pairs, cols: int = 6) -> np.ndarray:
    tiles = [np.concatenate([a, b], 0) for a, b in pairs]
    if not tiles:
        return np.zeros((8, 8, 3))
    h, w = tiles[0].shape[:2]
    rows = (len(tiles) + cols - 1) // cols
    sheet = np.ones((rows * h, cols * w, 3))
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = t
    return sheet
