"""Renderer benchmark at human scale: a surfel shell of the built-in humanoid seen from 2 m.

For N in {10k, 30k, 100k} surfels and 256² / 512² images, each configuration in its own process (so peak
memory is its own): forward ms (render with gradients enabled, proxies cached), backward ms (L1 loss), proxy
rebuild ms (exact proxies, high quality, as forward casts through; and ``proxy_rebuild_margin_ms``, the proxies
built as training builds its margin proxies: the default margin, their own polygon rule, ``proxy_shape_margin``),
peak RSS, hits per ray, and the ratios measured in the same process:
  (a) forward / bare K-layer ray_intersect_preliminary loop on the same proxies (the machine's ray-casting limit),
  (b) backward / forward,
  (v) Mitsuba's volprim_rf_basic (ellipsoids, forward + backward) / ours (forward + backward) on the same
      centres, rotations, scales, opacities and colours at the same N and resolution (``anchors.py``), and its
      ceiling ``ratio_v_ceiling_volprim_over_bare``: volprim's forward + backward over our bare cast alone, what (v)
      would be if our forward cost no more than its casting and our backward nothing,
and, for information only (not a target: it measures the reference's brute force), the torch reference / Dr.Jit
forward on a small scene (2k surfels, 64²).
Medians over repetitions after a warm-up (kernel compilation excluded). Not a test.

  .venv/bin/python benchmarks/render.py [--quick] [--json FILE] [--reps N]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

CONFIGS = [(10_000, 256), (30_000, 256), (100_000, 256), (10_000, 512), (30_000, 512), (100_000, 512)]
QUICK = [(10_000, 256), (30_000, 256)]


def _timer():
    import drjit as dr
    dr.sync_thread()
    return time.perf_counter()


def run_one(n: int, res: int, reps: int, K: int = 32) -> dict:
    sys.path.insert(0, str(Path(__file__).parent))
    from anchors import bare_loop, volprim_ms
    import drjit as dr
    import mitsuba as mi
    import numpy as np

    from lgs_mi import backend
    backend.init()
    from lgs_mi.render import Camera, RenderOptions, render
    from lgs_mi.render.proxies import ProxyScene, builds_fast, proxy_vertices
    from lgs_mi.render.surfel_math import surfel_frame
    from lgs_mi.shapes import humanoid
    from lgs_mi.surfels import SurfelCloud
    from lgs_mi.train.config import StageConfig

    cloud = SurfelCloud.concat(humanoid(n))
    for t in cloud.parameters().values():
        dr.enable_grad(t)
    cam = Camera.look_at([0.0, -2.0, 1.0], [0, 0, 0.9], width=res, height=res, fov_y_deg=55)
    opts = RenderOptions(K=K, background=(1.0, 1.0, 1.0), lowpass_extent=0.002)
    target = mi.TensorXf(np.full((res, res, 3), 0.5, np.float32))
    fwd, bwd, rebuild, bare = [], [], [], []
    out = None
    for i in range(reps + 1):
        t0 = _timer()
        out = render(cloud, cam, opts)
        dr.eval(out.rgb.array, out.depth.array, out.normal.array, out.distortion.array, out.labels.array)
        t1 = _timer()
        loss = dr.mean(dr.abs((out.rgb - target).array)) + 0.01 * dr.mean(out.distortion.array)
        dr.backward(loss)
        dr.eval(*[dr.grad(t) for t in cloud.parameters().values()])
        t2 = _timer()
        if i:
            fwd.append(1e3 * (t1 - t0))
            bwd.append(1e3 * (t2 - t1))
    with dr.suspend_grad():
        S = surfel_frame(cloud, cam, 0.002, opts)
        shape = opts.shape_for(res * res, len(cloud))     # the proxies the render above cast against
        verts = proxy_vertices(S, shape=shape)
        # the polygons training builds as its margin proxies (their own threshold where they are built fast)
        margin = StageConfig().proxy_margin
        shape_margin = opts.shape_for(res * res, len(cloud), builds_fast(margin))
        verts_margin = verts if shape_margin == shape else proxy_vertices(S, shape=shape_margin)
        dr.eval(verts, verts_margin)
        o, d, _ = cam.rays()
        dr.eval(o, d)
        casts_bare = 0
        rebuild_margin = []
        for i in range(reps + 1):
            t0 = _timer()
            ps = ProxyScene(mi.Float(verts), len(cloud), shape=shape)
            t1 = _timer()
            casts_bare = bare_loop(ps.scene, o, d, K, opts.advance_eps)
            t2 = _timer()
            # built as training builds its margin proxies (a shape group on llvm: lgs_mi.render.proxies; the
            # vertices are given), timed by the scene itself: its build, not the freeing after
            built_margin = ProxyScene(mi.Float(verts_margin), len(cloud), margin=margin, shape=shape_margin).build_ms
            if i:
                rebuild.append(1e3 * (t1 - t0))
                bare.append(1e3 * (t2 - t1))
                rebuild_margin.append(built_margin)
    med = statistics.median
    st = out.stats
    vp = volprim_ms(cloud, cam, K, reps)
    ours = med(fwd) + med(bwd)
    return {"surfels": len(cloud), "resolution": res, "K": K, "forward_ms": med(fwd), "backward_ms": med(bwd),
            "proxy_rebuild_ms": med(rebuild), "proxy_rebuild_margin_ms": med(rebuild_margin),
            "proxy_shape": shape, "proxy_shape_margin": shape_margin, "bare_loop_ms": med(bare),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "hits_per_ray": st["hits_per_ray"], "hits_per_hit_ray": st["hits_per_hit_ray"],
            "casts_per_ray": st["casts_per_ray"], "bare_casts_per_ray": casts_bare / (res * res),
            "saturated_fraction_of_hit_rays": st["saturated_rays"] / max(st["rays_hit"], 1),
            "ratio_a_forward_over_bare": med(fwd) / med(bare), "ratio_b_backward_over_forward": med(bwd) / med(fwd),
            **vp, "ratio_v_volprim_over_ours_fwd_bwd": (vp["volprim_forward_ms"] + vp["volprim_backward_ms"]) / ours,
            "ratio_v_ceiling_volprim_over_bare": (vp["volprim_forward_ms"] + vp["volprim_backward_ms"]) / med(bare),
            "reps": reps}


def run_torch_ratio(reps: int) -> dict:
    import drjit as dr
    import numpy as np
    import torch

    from lgs_mi import backend
    backend.init()
    from lgs_mi.render import Camera, RenderOptions, render
    from lgs_mi.shapes import humanoid
    from lgs_mi.surfels import SurfelCloud
    from lgs_mi_validation.contract import RefCamera
    from lgs_mi_validation.reference import render_reference

    cloud = SurfelCloud.concat(humanoid(2000))
    cam = Camera.look_at([0.0, -2.0, 1.0], [0, 0, 0.9], width=64, height=64, fov_y_deg=55)
    opts = RenderOptions(K=32, lowpass_extent=0.01)
    ref_cam = RefCamera(cam.K, cam.w2c[:3, :3], cam.w2c[:3, 3], cam.width, cam.height)  # timing only
    d = cloud.to_numpy()
    P = {k: torch.tensor(d[k], dtype=torch.float32) for k in ("means", "quats", "log_scales", "opacity_logits", "sh")}
    tdr, tref = [], []
    for i in range(reps + 1):
        t0 = _timer()
        out = render(cloud, cam, opts)
        dr.eval(out.rgb.array, out.depth.array)
        t1 = _timer()
        with torch.no_grad():
            r = render_reference(P, d["layers"], ref_cam, K=32, lowpass_extent=0.01)
        t2 = time.perf_counter()
        if i:
            tdr.append(1e3 * (t1 - t0))
            tref.append(1e3 * (t2 - t1))
    err = float(np.abs(out.numpy("rgb") - r["rgb"].numpy()).max())
    m = statistics.median
    return {"surfels": 2000, "resolution": 64, "drjit_forward_ms": m(tdr), "torch_reference_ms": m(tref),
            "ratio_c_torch_over_drjit": m(tref) / m(tdr), "rgb_max_abs_diff": err}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="10k and 30k surfels at 256² only (under a minute)")
    ap.add_argument("--json", help="write results as JSON")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--one", nargs=2, type=int, help=argparse.SUPPRESS)
    ap.add_argument("--torch", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.one:
        print(json.dumps(run_one(a.one[0], a.one[1], a.reps)))
        return 0
    if a.torch:
        print(json.dumps(run_torch_ratio(a.reps)))
        return 0
    configs = QUICK if a.quick else CONFIGS
    reps = min(a.reps, 3) if a.quick else a.reps
    rows = []
    for n, res in configs:
        r = subprocess.run([sys.executable, __file__, "--one", str(n), str(res), "--reps", str(reps)],
                           capture_output=True, text=True, env=os.environ.copy())
        if r.returncode:
            print(r.stderr, file=sys.stderr)
            return r.returncode
        row = json.loads(r.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(f"N={row['surfels']:>6} {res}²: fwd {row['forward_ms']:7.1f} ms  bwd {row['backward_ms']:6.1f} ms  "
              f"rebuild {row['proxy_rebuild_ms']:6.1f} ms (margin {row['proxy_rebuild_margin_ms']:5.1f})  bare {row['bare_loop_ms']:6.1f} ms  "
              f"peak {row['peak_rss_mb']:6.0f} MB  hits/ray {row['hits_per_ray']:.2f}  "
              f"(a) {row['ratio_a_forward_over_bare']:.2f}  (b) {row['ratio_b_backward_over_forward']:.2f}  "
              f"volprim fwd {row['volprim_forward_ms']:.0f} + bwd {row['volprim_backward_ms']:.0f} ms: "
              f"(v) {row['ratio_v_volprim_over_ours_fwd_bwd']:.2f} (ceiling: volprim / bare "
              f"{row['ratio_v_ceiling_volprim_over_bare']:.2f})", flush=True)
    r = subprocess.run([sys.executable, __file__, "--torch", "--reps", str(min(reps, 3))], capture_output=True,
                       text=True)
    if r.returncode:
        print(r.stderr, file=sys.stderr)
        return r.returncode
    tr = json.loads(r.stdout.strip().splitlines()[-1])
    print(f"(information) torch reference / Dr.Jit, 2k surfels 64²: {tr['torch_reference_ms']:.0f} ms / "
          f"{tr['drjit_forward_ms']:.1f} ms = {tr['ratio_c_torch_over_drjit']:.0f}")
    targets = {"a_forward_over_bare": "<= 1.5", "b_backward_over_forward": "<= 0.5",
               "v_volprim_over_ours_fwd_bwd": ">= 4 at 30k, 256²"}
    print("targets: " + ", ".join(f"({k}) {v}" for k, v in targets.items()))
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"configs": rows, "torch": tr, "targets": targets}, indent=1))
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
