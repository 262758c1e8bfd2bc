"""Stage-1 training benchmark: seconds per iteration and the share of each phase — surfel posing, proxy
rebuild (margin proxies, rebuilt when a surfel leaves its proxy or every ``proxy_max_age`` steps; pass
``--set proxy_margin=0`` to rebuild every step), ray tracing (K-buffer record + depth re-sort), compositing,
losses, backward and optimizer — measured with a sync after each phase (means over iterations, so the
occasional rebuild is amortised), and ``ratio_iteration_over_bare_cast``: that iteration over the bare K-layer cast
(``anchors.bare_cast_ms``) of training views on exact proxies of the final cloud. It times the loop body only; the
stage as the trainer runs it (SDS, evaluations, checkpoints) is ``benchmarks/stage.py``. Not a test.

``--backward both`` alternates the order-free fixed-point gradient sums (``fixed``, the default) with Dr.Jit's float
atomics (``float``, ``RenderOptions.deterministic=False``) iteration by iteration, and reports each one's phases and
``ratio_fixed_over_float`` (the cost of determinism, measured in one run).

  .venv/bin/python benchmarks/train.py --data DATASET [--preset quick] [--iters 20] [--backward fixed|float|both]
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
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--backward", choices=("fixed", "float", "both"), default="fixed")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import drjit as dr
    import mitsuba as mi

    from lgs_mi import backend
    backend.init()
    from lgs_mi.losses import dssim, l1
    from lgs_mi.render import RenderOptions, proxies_for
    from lgs_mi.render.composite import composite
    from lgs_mi.render.proxies import CACHE
    from lgs_mi.render.surfel_math import surfel_frame
    from lgs_mi.render.tracer import record, resort
    from lgs_mi.train.config import stage1_config
    from lgs_mi.train.stages.whole import Stage1
    from lgs_mi.train.trainer import Trainer

    cfg = stage1_config(a.preset, overrides=a.set)
    stage = Stage1(a.data, cfg)
    tr = Trainer(stage, cfg, Path("/tmp/lgs_mi_bench_train"), progress=False)

    def T():
        dr.sync_thread()
        return time.perf_counter()

    names = ("pose", "proxy_rebuild", "trace", "resort", "composite", "losses", "backward", "optimizer")
    modes = ("fixed", "float") if a.backward == "both" else (a.backward,)
    by_mode = {m: {k: [] for k in names} for m in modes}
    for k in tr.params.values():
        dr.enable_grad(k)
    CACHE.clear()
    builds = 0
    for it in range(a.iters + 2):
        v = stage.train[it % len(stage.train)]
        mode = modes[it % len(modes)]
        opts = RenderOptions(K=cfg.K, background=(1.0, 1.0, 1.0), lowpass_extent=stage.ctx.lowpass_extent,
                             proxy_margin=cfg.proxy_margin, proxy_max_age=cfg.proxy_max_age,
                             deterministic=mode == "fixed")
        t0 = T()
        posed = stage.ctx.poser.pose_cloud(stage.cloud(tr.params, tr.layers))
        dr.eval(posed.means.array, posed.quats.array)
        t1 = T()
        S = surfel_frame(posed, v.camera, stage.ctx.lowpass_extent, opts, None)
        px, built = proxies_for(S, stage.ctx.lowpass_extent, opts, v.camera.width * v.camera.height)
        builds += built
        t2 = T()
        o, d, pix = v.camera.rays()
        fwd = tuple(dr.opaque(mi.Float, float(x)) for x in v.camera.forward)
        kb = record(px, S, o, d, pix, fwd, opts)
        t2b = T()
        if px.margin > 0 and not built:
            kb, _ = resort(kb, S, o, d, pix, fwd, opts)
        t3 = T()
        c = composite(S, kb, o, d, pix, fwd, mi.Color3f(1, 1, 1), 1, opts)
        dr.eval(c["rgb"])
        t4 = T()
        inv = dr.zeros(mi.UInt32, v.camera.width * v.camera.height)
        dr.scatter(inv, dr.arange(mi.UInt32, dr.width(kb.rays)), kb.rays)
        rgb = dr.select(kb.hits > 0, dr.gather(mi.Color3f, c["rgb"], inv, kb.hits > 0), mi.Color3f(1, 1, 1))
        img = mi.TensorXf(dr.ravel(rgb), shape=(v.camera.height, v.camera.width, 3))
        rgb_t, a_t = stage.ctx.target(v)
        target = rgb_t * a_t + (1.0 - a_t)
        loss = 0.8 * l1(img, target) + 0.2 * dssim(img, target)
        dr.eval(loss)
        t5 = T()
        dr.backward(loss)
        dr.eval(*[dr.grad(p) for p in tr.params.values()])
        t6 = T()
        tr.params = tr.optim.step(tr.params)
        t7 = T()
        if it >= 2:
            for k, (x, y) in zip(by_mode[mode], ((t0, t1), (t1, t2), (t2, t2b), (t2b, t3), (t3, t4), (t4, t5), (t5, t6), (t6, t7))):
                by_mode[mode][k].append(1e3 * (y - x))
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from anchors import bare_cast_ms
    with dr.suspend_grad():
        posed = stage.ctx.poser.pose_cloud(stage.cloud(tr.params, tr.layers))
    bare = bare_cast_ms(posed, [v.camera for v in stage.train[:4]], cfg.K, stage.ctx.lowpass_extent)
    tables = {m: {k: statistics.mean(v) for k, v in ph.items()} for m, ph in by_mode.items()}
    med = tables[modes[0]]
    total = sum(med.values())
    res = {"data": a.data, "preset": a.preset, "surfels": len(tr.layers), "resolution": [stage.train[0].camera.width,
                                                                                         stage.train[0].camera.height],
           "ms_per_iteration": total, "phases_ms": med, "proxy_builds": builds, "iterations": a.iters + 2,
           "proxy_margin": cfg.proxy_margin, "shares": {k: v / total for k, v in med.items()},
           "bare_cast_ms": bare, "ratio_iteration_over_bare_cast": total / bare, "backward": modes[0]}
    if len(modes) == 2:
        res["float"] = {"ms_per_iteration": sum(tables["float"].values()), "phases_ms": tables["float"]}
        res["ratio_fixed_over_float"] = total / res["float"]["ms_per_iteration"]
    print(f"{len(tr.layers)} surfels at {res['resolution'][0]}x{res['resolution'][1]}: {total:.0f} ms per iteration "
          f"(proxy margin {cfg.proxy_margin}: {builds} builds in {a.iters + 2} iterations)")
    for k, v in med.items():
        extra = f"   float atomics {tables['float'][k]:7.1f} ms" if len(modes) == 2 else ""
        print(f"  {k:14s} {v:7.1f} ms  {100 * v / total:5.1f} %{extra}")
    if len(modes) == 2:
        print(f"fixed-point over float-atomic backward, whole iteration: {res['ratio_fixed_over_float']:.3f}")
    print(f"bare {cfg.K}-layer cast {res['bare_cast_ms']:.1f} ms: iteration / bare cast "
          f"{res['ratio_iteration_over_bare_cast']:.2f}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
