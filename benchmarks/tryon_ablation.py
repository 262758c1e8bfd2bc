"""The scale-constraint ablation of try-on (paper Fig. 6b): one garment decomposed with and without stage 3's
scale clip (``benchmarks/decompose_ablation.py`` makes both from one stage 1: its ``full`` and ``no_scale_clip``
runs), each tried on the same body in the same poses. Writes side-by-side pictures (GT | clip 0.01 | no clip) and
a JSON table of the scores. Not a test.

  .venv/bin/python benchmarks/tryon_ablation.py --body RUN_B --clip RUN_A --no-clip RUN_A2 -o OUT [--pose P ...]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    sys.path.insert(0, str(ROOT))
    from lgs_mi.pipeline.repose import parse_pose, run_tryon
    from lgs_mi.report import save_png
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--body", required=True)
    ap.add_argument("--clip", required=True, help="garment run with stage3.scale_clip=0.01 (the default)")
    ap.add_argument("--no-clip", required=True, help="the same garment with stage3.scale_clip=none")
    ap.add_argument("-o", "--out", required=True)
    ap.add_argument("--pose", nargs="*", default=["arms_raised", "seated_bend"])
    a = ap.parse_args(argv)
    out = Path(a.out)
    poses = [parse_pose(p) for p in a.pose]
    runs = {name: run_tryon(a.body, g, poses, out / name, views=6, gifs=False, progress=print)
            for name, g in (("clip", a.clip), ("no_clip", a.no_clip))}
    rows = []
    from PIL import Image
    for i, r in enumerate(runs["clip"]["poses"]):
        n = runs["no_clip"]["poses"][i]
        rows.append({"pose": r["pose"], **{f"clip_{k}": v for k, v in r["mean"].items()},
                     **{f"no_clip_{k}": v for k, v in n["mean"].items()}})
        for img in r["images"]:
            c, nc = (np.asarray(Image.open(out / k / img), np.float64) / 255 for k in ("clip", "no_clip"))
            w = c.shape[1] // 3
            save_png(out / f"side_{img.replace('/', '_')}", np.concatenate([c[:, :2 * w], nc[:, w:2 * w]], 1))
    (out / "ablation.json").write_text(json.dumps(rows, indent=1))
    keys = ("psnr", "psnr_masked", "ssim_masked", "iou")
    print("pose          " + "  ".join(f"{k:>11} clip/none" for k in keys))
    for r in rows:
        print(f"{r['pose']:<13} " + "  ".join(f"{r['clip_' + k]:>10.3f}/{r['no_clip_' + k]:<8.3f}" for k in keys))
    return 0


if __name__ == "__main__":
    sys.exit(main())
