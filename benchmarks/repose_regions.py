"""Where a reposed run's error lies: in pixels made by surfels the training views saw well, or by the others.

Every surfel of the run's layers (bound to their meshes, in the capture pose) gets its blending weights over the
training views (every second one); a surfel is *seen* when its largest weight exceeds ``--seen`` (0.5: it made at
least half of some pixel's colour) in at least ``--min-views`` of those views (1: in any; more asks whether a pose
shows surfaces the capture saw from few directions only). In a pose, each GT-masked pixel of the test views goes to the *seen* part when at least half
of its colour comes from seen surfels (a render with the seen surfels white and the others black), else to the
*unseen* part; per part, its share of the pixels and of the squared error and its pooled PSNR (the repose scores
average per-view PSNRs, so they read a little higher). Run it for the capture pose too: its split is the baseline
the pose is compared with. Not a test.

  .venv/bin/python benchmarks/repose_regions.py RUN --pose walking arms_raised [--seen 0.5] [--min-views 1] [--views 6]
      [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def seen_surfels(layers, threshold: float, min_views: int = 1, every: int = 2) -> np.ndarray:
    """(N,) bool over the inner then the outer surfels: seen by at least ``min_views`` of the training views in the
    capture pose."""
    import drjit as dr

    from lgs_mi.render import RenderOptions, render
    from lgs_mi.surfels import SurfelCloud
    from lgs_mi.train.data import load_views
    cap = layers.posed("capture")
    cloud = SurfelCloud.concat([cap["inner"], cap["outer"]])
    views = np.zeros(len(cloud), np.int64)
    with dr.suspend_grad():
        for v in load_views(layers.data_dir, "train")[::every]:
            views += render(cloud, v.camera, RenderOptions(K=32, background=(1, 1, 1))).max_weights() > threshold
    return views >= min_views


def split(layers, pose: str, seen: np.ndarray, views: int) -> dict:
    import mitsuba as mi

    from lgs_mi.pipeline import repose as R
    from lgs_mi.surfels import SH_C0, SurfelCloud
    meta = json.loads((layers.data_dir / "dataset.json").read_text())
    posed = layers.posed(pose if pose != layers.capture_pose else "capture")
    scan = R.gt_scan(meta["spec"], pose)
    cams = R.test_cameras(scan, meta["rig"], views)
    gt = R.render_gt(scan, cams, meta)
    both = SurfelCloud.concat([posed["inner"], posed["outer"]])
    centre = np.asarray(both.means.numpy()).mean(0)
    sh = np.zeros(np.asarray(both.sh.numpy()).shape, np.float32)
    sh[:, 0, :] = ((seen.astype(np.float32) - 0.5) / SH_C0)[:, None]
    flag = SurfelCloud(both.means, both.quats, both.log_scales, both.opacity_logits, mi.TensorXf(sh), both.layers)
    err = {"seen": 0.0, "unseen": 0.0}
    px = {"seen": 0, "unseen": 0}
    for (rgb, _), (f, fa), (grgb, ga) in zip(R.render_clouds([posed["inner"], posed["outer"]], cams, layers.K, centre),
                                             R.render_clouds([flag], cams, layers.K, centre), gt):
        m = ga[..., 0] > 0.5
        e = ((rgb - grgb) ** 2).mean(-1)
        # the seen surfels' share of the pixel's colour: the flag render over white is share·α + (1 − α)
        share = np.where(fa[..., 0] > 0.05, (f.mean(-1) - (1 - fa[..., 0])) / np.maximum(fa[..., 0], 1e-6), 1.0)
        for part, mm in (("seen", m & (share >= 0.5)), ("unseen", m & (share < 0.5))):
            err[part] += float(e[mm].sum())
            px[part] += int(mm.sum())
    n, total = sum(px.values()), sum(err.values())
    out = {part: {"pixels": px[part] / n, "squared_error": err[part] / total,
                  "psnr": float(10 * np.log10(px[part] / max(err[part], 1e-12)))} for part in px}
    out["psnr_masked_pooled"] = float(10 * np.log10(n / total))
    return out


def main(argv=None):
    from lgs_mi import backend
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("--pose", nargs="+", default=["arms_raised"])
    ap.add_argument("--seen", type=float, default=0.5)
    ap.add_argument("--min-views", type=int, default=1)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--json", default="")
    a = ap.parse_args(argv)
    backend.init()
    from lgs_mi.pipeline.animate import LayerSet
    layers = LayerSet.from_run(a.run)
    seen = seen_surfels(layers, a.seen, a.min_views)
    n_in = len(layers.inner.face)
    r = {"seen_inner": float(seen[:n_in].mean()), "seen_outer": float(seen[n_in:].mean())}
    print(f"seen (max weight > {a.seen} in {a.min_views} views or more): {100 * r['seen_inner']:.1f} % of the inner surfels, "
          f"{100 * r['seen_outer']:.1f} % of the outer")
    for p in a.pose:
        r[p] = s = split(layers, p, seen, a.views)
        print(f"{p}: pooled masked {s['psnr_masked_pooled']:.2f} dB; " + "; ".join(
            f"{k} {100 * s[k]['pixels']:.1f} % of the pixels, {100 * s[k]['squared_error']:.1f} % of the error, "
            f"{s[k]['psnr']:.2f} dB" for k in ("seen", "unseen")))
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1))


if __name__ == "__main__":
    main()
