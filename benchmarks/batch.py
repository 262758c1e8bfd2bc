"""Batch benchmark: N subjects decomposed by ``lgs-mi batch decompose`` (local Ray, ``--workers`` CPUs, one CPU per
task) against a sequential loop of the single command ``lgs-mi decompose`` (each at every core), on the same
datasets and settings; throughput ratio, Ray's start-up, and whether the outputs are the same bits. Not a test.

The subjects are copies of one dataset (``--data``, or ``scenes/tiny.yaml`` rendered at ``--res``): the work per
subject is the same, so the ratio is the scheduling's alone.

  .venv/bin/python benchmarks/batch.py [--subjects 4] [--iterations 100] [--res 48] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LGS = [sys.executable, "-m", "lgs_mi.cli"]


def settings(iterations: int) -> list:
    ov = []
    for s in ("stage1", "stage2", "stage3"):
        ov += [f"{s}.iterations={iterations}", f"{s}.eval_every={iterations}", f"{s}.eval_views=2",
               f"{s}.grid_resolution=48", f"{s}.surfels=3000"]
    return ov + ["mesh_resolution=96"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subjects", type=int, default=4)
    ap.add_argument("--iterations", type=int, default=100, help="per stage")
    ap.add_argument("--res", type=int, default=48)
    ap.add_argument("--data", help="a dataset to copy (default: scenes/tiny.yaml at --res)")
    ap.add_argument("--workers", type=int, default=os.cpu_count())
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="lgs_mi_bench_batch_"))
    data = Path(a.data) if a.data else tmp / "tiny"
    if not a.data:
        subprocess.run(LGS + ["dataset", str(ROOT / "scenes" / "tiny.yaml"), "-o", str(data), "--res", str(a.res)],
                       check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    sets = settings(a.iterations)
    names = [f"s{i}" for i in range(a.subjects)]
    (tmp / "subjects.yaml").write_text(json.dumps({"subjects": [{"data": str(data), "name": n} for n in names]}))
    t0 = time.perf_counter()
    for n in names:
        subprocess.run(LGS + ["decompose", str(data), "-o", str(tmp / "seq" / n), "--preset", "quick", "--set"]
                       + sets, check=True, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t_seq = time.perf_counter() - t0
    t0 = time.perf_counter()
    p = subprocess.run(LGS + ["batch", "decompose", str(tmp / "subjects.yaml"), "-o", str(tmp / "batch"),
                              "--preset", "quick", "--workers", str(a.workers), "--set"] + sets,
                       cwd=ROOT, capture_output=True, text=True)
    t_batch = time.perf_counter() - t0
    if p.returncode:
        print(p.stdout, p.stderr)
        return 1
    ray_up = next(float(ln.split(" in ")[1].split(" s")[0]) for ln in p.stdout.splitlines() if "Ray up in" in ln)
    files = ("layers/composite_canonical.ply", "layers/inner_mesh.ply", "layers/outer_mesh.ply")
    same = all((tmp / "seq" / n / f).read_bytes() == (tmp / "batch" / n / f).read_bytes() for n in names
               for f in files)
    r = {"subjects": a.subjects, "iterations_per_stage": a.iterations, "resolution": a.res, "cpus": os.cpu_count(),
         "workers": a.workers, "sequential_s": t_seq, "batch_s": t_batch, "throughput_ratio": t_seq / t_batch,
         "ray_start_s": ray_up, "same_bits": same}
    print(json.dumps(r, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1))
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
