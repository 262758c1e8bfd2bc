"""Where a reposed run's error lies: by the GT's label under each pixel and by the silhouette band, against the best
a relighting of the same surfels could do.

For each pose, the run's layers are posed and rendered with the generator's GT as ``lgs-mi repose`` scores them
(``pipeline.repose.render_pose``), the GT with its per-pixel labels (body, garment, inner garment), and once
more lit as in the capture pose. Each GT-masked pixel (alpha > 0.5) goes with its label and with the *band* (within
``--band`` pixels of the GT mask's edge) or the inside. Per region: its share of the pixels, its mean squared error
per pixel, its share of the pose's error, and the same error for the *oracle*: the colours as learnt times the GT's
own per-pixel ratio (its render over its render lit as in the capture pose), what a perfect relighting of the same
surfels would give. The pooled masked PSNR of each and the one the pose would reach at the capture pose's per-pixel
errors of band and inside (``--pose`` must list ``capture`` first for that). Not a test.

  .venv/bin/python benchmarks/repose_error_split.py RUN --pose capture arms_raised [--views 6] [--band 2] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

NAMES = {1: "body", 2: "garment", 3: "inner garment"}


def renders(layers, pose: str, meta: dict, capture_scan, views: int) -> dict:
    """The posed layers (relit and as learnt), the GT, the GT lit as in the capture pose, its labels; (K,H,W,·)."""
    from lgs_mi.dataset.mitsuba_gt import GTScene
    from lgs_mi.mesh.deform import DepenetrationConfig
    from lgs_mi.pipeline import repose as R
    r = R.render_pose(layers, pose, meta["spec"], meta, views, DepenetrationConfig(), capture_scan)
    scene = GTScene(r["gt_scan"].combined_meshes())
    stack = lambda xs, i: np.stack([x[i] for x in xs])
    return {"gt": stack(r["gt"], 0), "alpha": stack(r["gt"], 1)[..., 0], "gt_capture_light": stack(r["carried"], 0),
            "pred": stack(r["pred"], 0), "baked": stack(r["baked"], 0),
            "labels": np.stack([scene.render(c, 1, "albedo").labels for c in r["cameras"]])}


def split(r: dict, band: int) -> dict:
    from scipy import ndimage
    m = r["alpha"] > 0.5
    edge = np.stack([mi ^ ndimage.binary_erosion(mi, iterations=band) for mi in m])
    ratio = np.where(r["gt_capture_light"] > 1e-3, r["gt"] / np.maximum(r["gt_capture_light"], 1e-3), 1.0)
    err = ((r["pred"] - r["gt"]) ** 2).mean(-1)
    oracle = ((np.clip(r["baked"] * ratio, 0, 1) - r["gt"]) ** 2).mean(-1)
    n = int(m.sum())
    rows = []
    for k, name in NAMES.items():
        for part, sel in (("band", edge), ("inside", ~edge)):
            s = m & (r["labels"] == k) & sel
            if s.any():
                rows.append({"label": name, "part": part, "pixel_share": float(s.sum() / n),
                             "error_per_pixel": float(err[s].mean()), "error_share": float(err[s].sum() / err[m].sum()),
                             "oracle_error_per_pixel": float(oracle[s].mean())})
    psnr = lambda e: float(10 * np.log10(1.0 / e))
    return {"pixels": n, "psnr_pooled": psnr(err[m].mean()), "oracle_psnr_pooled": psnr(oracle[m].mean()),
            "band_share": float((m & edge).sum() / n), "band_error_per_pixel": float(err[m & edge].mean()),
            "inside_error_per_pixel": float(err[m & ~edge].mean()), "regions": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("--pose", nargs="+", default=["capture", "arms_raised"])
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--band", type=int, default=2)
    ap.add_argument("--json", default="")
    a = ap.parse_args(argv)
    from lgs_mi.pipeline import repose as R
    from lgs_mi.pipeline.animate import LayerSet
    layers = LayerSet.from_run(Path(a.run))
    meta = json.loads((layers.data_dir / "dataset.json").read_text())
    capture_scan = R.gt_scan(meta["spec"], layers.capture_pose)
    out = {}
    for pose in a.pose:
        out[pose] = s = split(renders(layers, pose, meta, capture_scan, a.views), a.band)
        print(f"{pose}: pooled masked PSNR {s['psnr_pooled']:.2f} dB (oracle relighting {s['oracle_psnr_pooled']:.2f}), "
              f"band {100 * s['band_share']:.1f} % of the pixels")
        for q in s["regions"]:
            print(f"  {q['label']:14s} {q['part']:6s} {100 * q['pixel_share']:5.1f} % px  error/px "
                  f"{1e4 * q['error_per_pixel']:7.2f}e-4 (oracle {1e4 * q['oracle_error_per_pixel']:7.2f}e-4)  "
                  f"{100 * q['error_share']:5.1f} % of the error")
        if "capture" in out and pose != "capture":
            c = out["capture"]
            e = s["band_share"] * c["band_error_per_pixel"] + (1 - s["band_share"]) * c["inside_error_per_pixel"]
            s["psnr_at_capture_errors"] = float(10 * np.log10(1.0 / e))
            print(f"  at the capture pose's per-pixel errors of band and inside: {s['psnr_at_capture_errors']:.2f} dB")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
