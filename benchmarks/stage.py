"""Stage benchmark: a stage as the trainer really runs it (``run_stage``: SDS, held-out evaluations, checkpoints,
the final evaluation and report all included), with the share of each phase, against the wall time of the same run
uninstrumented and against the machine's ray-casting limit. Not a test.

Two runs of a stage (stage 1 by default; stages 2–4 on the earlier stages of a finished or partial ``lgs-mi
decompose`` run, ``--run``) on the same dataset and settings, in one process, the uninstrumented one first:
  (1) plain: wall seconds, as ``lgs-mi train stage1`` / ``lgs-mi decompose`` spend them;
  (2) instrumented: ``lgs_mi.timing.TIMER`` on (a sync at each phase end, nested phases charged their own time),
      the phase table, and the agreement of its wall time with (1) (``instrumented_over_plain``).
Then the bare K-layer cast (``benchmarks/anchors.py``: K closest-hit casts per ray, no evaluation) of each
training view on exact proxies of what the stage's views show (its trained surfels, and the frozen layer beside
them in stages 2 and 3) in the observed pose, median over views, and
``ratio_iteration_over_bare_cast``: seconds of the plain run's training iterations (everything amortised, setup
excluded) per iteration over that cast.

  .venv/bin/python benchmarks/stage.py --data DATASET [--stage stage3 --run DECOMPOSE_RUN] [--preset quick]
      [--set KEY=VALUE ...] [--json FILE]

``--set`` takes the stage's own keys (``iterations=300``, not ``stage3.iterations=300``); the stage is built as
``lgs-mi decompose`` builds it (``pipeline.decompose.build_stage``).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(name, data, decomposition, cfg, run_dir):
    from lgs_mi.pipeline.decompose import build_stage
    from lgs_mi.train.run import run_stage
    t0 = time.perf_counter()
    stage = build_stage(name, data, decomposition, cfg)
    t1 = time.perf_counter()
    metrics = run_stage(stage, cfg, run_dir, data, progress=False)
    t2 = time.perf_counter()
    return stage, metrics, t1 - t0, t2 - t1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--stage", default="stage1", choices=["stage1", "stage2", "stage3", "stage4"])
    ap.add_argument("--run", help="the lgs-mi decompose run whose earlier stages a stage 2–4 starts from")
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--set", nargs="*", default=[])
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from lgs_mi import backend
    backend.init()
    from lgs_mi.timing import TIMER
    from lgs_mi.train.config import stage_config
    if a.stage != "stage1" and not a.run:
        ap.error(f"--stage {a.stage} needs --run: a decomposition holding the stages before it")
    cfg = stage_config(a.stage, a.preset, overrides=a.set)
    tmp = Path(tempfile.mkdtemp(prefix="lgs_mi_bench_stage_"))
    try:
        stage, m_plain, setup_plain, wall_plain = _run(a.stage, a.data, a.run, cfg, tmp / "plain")
        TIMER.reset()
        TIMER.enabled = True
        _, m_inst, setup_inst, wall_inst = _run(a.stage, a.data, a.run, cfg, tmp / "timed")
        TIMER.enabled = False
        phases = TIMER.summary()
        import mitsuba as mi
        from anchors import bare_cast_ms
        from lgs_mi.surfels import SurfelCloud
        from lgs_mi.train.checkpoint import load_run
        done = load_run(tmp / "plain")
        params = {k: mi.TensorXf(v) for k, v in done["params"].items()}
        trained = stage.ctx.poser.pose_cloud(SurfelCloud.concat(stage.composite(params, done["layers"])))
        bare = bare_cast_ms(trained, [v.camera for v in stage.train[:: max(1, len(stage.train) // 8)]], cfg.K,
                            stage.ctx.lowpass_extent, reps=3)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    its = m_plain["iterations"]
    timed = sum(p["seconds"] for p in phases.values())
    per_it = 1e3 * m_plain["seconds"] / its
    res = {"data": a.data, "stage": a.stage, "run": a.run, "preset": a.preset, "overrides": a.set, "iterations": its,
           "surfels": m_plain["surfels"],
           "setup_s": setup_plain, "wall_s": wall_plain, "training_s": m_plain["seconds"],
           "ms_per_iteration_amortised": per_it,
           "instrumented_wall_s": wall_inst, "instrumented_over_plain": wall_inst / wall_plain,
           "phases_cover": timed / wall_inst, "phases": phases,
           "bare_cast_ms": bare, "ratio_iteration_over_bare_cast": per_it / bare,
           "psnr_masked": [m_plain["final"]["mean"]["psnr_masked"], m_inst["final"]["mean"]["psnr_masked"]]}
    print(f"{a.stage} {a.preset} {' '.join(a.set)}: {its} iterations, {m_plain['surfels']} surfels; setup "
          f"{setup_plain:.1f} s, run {wall_plain:.1f} s ({m_plain['seconds']:.1f} s training + evaluations: "
          f"{per_it:.0f} ms per iteration amortised); instrumented {wall_inst:.1f} s "
          f"({100 * (wall_inst / wall_plain - 1):+.1f} %), phases cover {100 * timed / wall_inst:.1f} %")
    print(f"bare {cfg.K}-layer cast of a training view {bare:.1f} ms: iteration / bare cast "
          f"{per_it / bare:.2f}")
    for k, p in phases.items():
        if p["share"] >= 0.002:
            print(f"  {100 * p['share']:5.1f} %  {p['seconds']:7.2f} s  {p['calls']:5d}×  {k}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
