"""SDS step benchmark: milliseconds per SDS step (render the SDS views + prior + backward into the surfels) for
batch 1, 4 and 8 with the embedded prior, against a plain stage-1 iteration (no SDS) on the same dataset and
preset, measured in one run (medians over iterations). Not a test.

Without shipped weights it times a randomly initialised network of the same configuration (the cost does not
depend on the weights) and says so.

Each batch's steps run a second time with the phase timer on (``lgs_mi.timing``): the JSON row's
``phases_ms_per_step`` (the SDS views' ray casts, compositing and proxies; the prior; the skeletons; the backward)
and ``ratio_renders_to_stage1_iteration``, what the SDS views' renders alone cost against a plain iteration (their
forward passes; their backward is in ``sds: backward``), a floor under ``ratio_to_stage1_iteration`` whatever the
prior costs.

``--from RUN`` times both on the surfels of a trained stage-1 run of that dataset instead of the initial ones (a
trained cloud is more opaque and has other sizes, so its rays cost what they cost in the second half of stage 1).

  .venv/bin/python benchmarks/guidance.py --data DATASET [--from STAGE1_RUN] [--preset quick] [--iters 8]
      [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--set", nargs="*", default=[])
    ap.add_argument("--from", dest="start", help="a stage-1 run of DATASET whose trained surfels are timed")
    ap.add_argument("--iters", type=int, default=8)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4, 8])
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import drjit as dr
    from lgs_mi import backend
    backend.init()
    from lgs_mi.guidance.embedded import WEIGHTS, EmbeddedPrior, EmbeddedPriorConfig, build_net
    from lgs_mi.timing import TIMER
    from lgs_mi.train.config import stage1_config
    from lgs_mi.train.stages.whole import Stage1
    from lgs_mi.train.trainer import Trainer
    cfg = stage1_config(a.preset, overrides=a.set)
    stage = Stage1(a.data, cfg)
    tr = Trainer(stage, cfg, Path("/tmp/lgs_mi_bench_guidance"), progress=False)
    if WEIGHTS.is_file():
        prior, note = EmbeddedPrior(), "shipped weights"
    else:
        mc = EmbeddedPriorConfig()
        prior, note = EmbeddedPrior(net=build_net(mc).eval().requires_grad_(False), cfg=mc), \
            "no shipped weights: a random network of the same configuration"
    if a.start:
        import mitsuba as mi
        from lgs_mi.train.checkpoint import load_run
        done = load_run(a.start)
        if done["stage"] != "stage1" or Path(done["data"]).resolve() != Path(a.data).resolve():
            ap.error(f"--from {a.start}: a {done['stage']} run of {done['data']}, not a stage-1 run of {a.data}")
        tr.params = {k: mi.TensorXf(v) for k, v in done["params"].items()}
        tr.layers = done["layers"]
    for v in tr.params.values():
        dr.enable_grad(v)

    def T():
        dr.sync_thread()
        return time.perf_counter()

    # a plain stage-1 iteration (forward + losses + backward) of the late schedule, as the trainer runs it, without
    # its SDS step (the stage attaches the preset's prior; until 2026-12-23 this baseline included a batch-1 SDS step)
    stage.sds = None
    plain = []
    for it in range(a.iters + 2):
        v = stage.train[it % len(stage.train)]
        t0 = T()
        out, terms = stage.step(cfg.iterations, tr.params, tr.layers, v, (1.0, 1.0, 1.0))
        dr.backward(sum(terms.values()))
        for p in tr.params.values():
            dr.clear_grad(p)
        plain.append(T() - t0)
    base = statistics.median(plain[2:])
    rows = []
    for B in a.batches:
        g = cfg.guidance
        g.prior, g.batch, g.start, g.weight = "embedded", B, -1, 1e-5
        stage.attach_guidance(prior)
        hook = stage.sds

        def sds_step(it):
            terms = hook(it, lambda cam, bg, pose: stage.ctx.render(stage.cloud(tr.params, tr.layers), cam, bg,
                                                                     pose=pose))
            with TIMER.phase("sds: backward"):
                dr.backward(terms["sds"])
                for p in tr.params.values():
                    dr.clear_grad(p)

        times = []
        for it in range(a.iters + 2):
            t0 = T()
            sds_step(it)
            times.append(T() - t0)
        # the same steps again with the phase timer on (a sync at each phase end): where a step's time goes
        TIMER.reset()
        TIMER.enabled = True
        for it in range(a.iters):
            sds_step(it)
        TIMER.enabled = False
        phases = {k: 1000 * v["seconds"] / a.iters for k, v in TIMER.summary().items()}
        ms = 1000 * statistics.median(times[2:])
        renders = sum(v for k, v in phases.items() if k.startswith("sds: render views"))
        rows.append({"batch": B, "ms_per_sds_step": ms, "ratio_to_stage1_iteration": ms / (1000 * base),
                     "phases_ms_per_step": phases, "renders_ms_per_step": renders,
                     "ratio_renders_to_stage1_iteration": renders / (1000 * base)})
    res = {"dataset": str(a.data), "from": a.start, "preset": a.preset, "prior": prior.describe(), "weights": note,
           "sds_resolution": cfg.guidance.cameras.resolution, "stage1_iteration_ms": 1000 * base, "rows": rows}
    print(f"prior: {res['prior']} ({note}); SDS renders {res['sds_resolution']}², prior input {prior.resolution}²")
    print(f"plain stage-1 iteration ({a.preset}): {1000 * base:.0f} ms (median of {a.iters})")
    print(f"  {'batch':>5} {'ms/SDS step':>12} {'× stage-1 iteration':>20} {'renders alone ×':>16}")
    for r in rows:
        print(f"  {r['batch']:>5} {r['ms_per_sds_step']:>12.0f} {r['ratio_to_stage1_iteration']:>20.2f} "
              f"{r['ratio_renders_to_stage1_iteration']:>16.2f}")
        print("        " + ", ".join(f"{k.removeprefix('sds: ')} {v:.0f}" for k, v in r["phases_ms_per_step"].items()
                                     if v >= 1) + " ms per step (instrumented)")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
