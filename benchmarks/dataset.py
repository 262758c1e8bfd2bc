"""Dataset renderer benchmark: seconds per view of the Mitsuba GT renderer at 256² and 512², and the wall time
of a whole dataset (72 + 72 views with the layer renders of the test views) at 256². Not a test.

  .venv/bin/python benchmarks/dataset.py [--scene scenes/male_tshirt_trousers.yaml] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "male_tshirt_trousers.yaml"))
    ap.add_argument("--json")
    ap.add_argument("--views", type=int, default=8, help="views timed per resolution")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from lgs_mi import backend
    backend.init()
    from lgs_mi.dataset.mitsuba_gt import GTScene
    from lgs_mi.dataset.rig import RigConfig, sphere_views
    from lgs_mi.dataset.writer import write_dataset
    from lgs_mi.scan.layered import build_scan, load_spec
    import numpy as np

    t0 = time.perf_counter()
    scan = build_scan(load_spec(a.scene))
    t_scan = time.perf_counter() - t0
    allv = np.concatenate([m.vertices for m in scan.meshes()])
    c, r = 0.5 * (allv.min(0) + allv.max(0)), 0.5 * float(np.ptp(allv[:, 2]))
    scene = GTScene(scan.combined_meshes())
    res = {"scene": Path(a.scene).stem, "scan_build_s": t_scan}
    for R in (256, 512):
        cams = sphere_views(c, r, RigConfig(resolution=R), "train")[: a.views + 1]
        times = []
        for i, cam in enumerate(cams):
            t = time.perf_counter()
            scene.render(cam)
            if i:
                times.append(time.perf_counter() - t)
        res[f"s_per_view_{R}"] = statistics.median(times)
        print(f"{R}²: {res[f's_per_view_{R}']:.3f} s per view (median of {len(times)}, 9 spp, lit, shadows)")
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        meta = write_dataset(scan, Path(d) / "ds", RigConfig(resolution=256), progress=False)
        res["dataset_256_s"] = time.perf_counter() - t
    print(f"whole dataset at 256² ({meta['views']['train']} + {meta['views']['test']} views, with layer renders "
          f"and meshes): {res['dataset_256_s']:.1f} s (+ {t_scan:.1f} s scan build); target < 120 s")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
