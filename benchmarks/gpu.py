"""The cuda variant on an offline GPU machine: prepared here, run there. Not a test (CI never has a GPU).

``benchmarks/gpu.sh`` drives it; the three steps:

  wheels DIR      (here, with PyPI) mitsuba / drjit wheels for the GPU machine's Python (``--python 3.12``), the
                  mitsuba wheel slimmed to the variants lgs-mi runs (cuda_ad_rgb, llvm_ad_rgb, and scalar_rgb),
                  so that the wheels and the repository travel together in 64 MiB. Nothing else is needed there:
                  numpy, scipy, torch, scikit-image, matplotlib, pyyaml, pillow and tqdm are on such machines.
  reference FILE  (here, llvm) renders of fixed scenes — two clouds of the built-in humanoid (opaque, translucent),
                  3 views at 128² — with every image channel, the gradients of a fixed loss with respect to every
                  parameter, and a 30-iteration smoke fit's PSNR curve; written as .npz.
  check FILE      (there, cuda) the same renders, gradients and fit, compared with FILE: per channel the largest and
                  the 99.9th-percentile absolute difference and the PSNR of rgb, per parameter the relative L2
                  error of the gradient, the hits per ray, and the fit's final PSNR; exits 1 when a tolerance
                  (``TOL``) is exceeded. ``--json`` writes every number.

The renderer itself is the same code on both variants (no llvm-only type in ``lgs_mi``); what differs is the
ray tracer under the K-buffer (Embree on llvm, OptiX on cuda), so hit order can differ only where two proxies
are hit at nearly the same distance — hence tolerances on percentiles rather than exact equality.
"""
from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MITSUBA, DRJIT = "mitsuba==3.9.1", "drjit==1.5.0"      # pyproject.toml's pins
KEEP_VARIANTS = ("cuda_ad_rgb", "llvm_ad_rgb", "scalar_rgb")
VARIANT_MODULE = re.compile(r"^(scalar|llvm|cuda)_\w+$")   # mitsuba/<variant>.cpython-*.so
# Mitsuba loads plugins on first use: the first eight are the ones the renderer, its cross-check, the smoke fit and
# the volprim anchor loaded (read from /proc/self/maps on llvm); then those the dataset's ground-truth scene names
# (bitmap / mesh_attribute textures, dataset/mitsuba_gt.py) and a few common scene plugins.
KEEP_PLUGINS = ("box", "diffuse", "ellipsoids", "hdrfilm", "independent", "merge", "perspective", "uniform",
                "bitmap", "mesh_attribute", "srgb", "path", "direct", "constant", "envmap", "point", "gaussian",
                "ply", "obj", "twosided")
CHANNELS = ("rgb", "alpha", "depth", "normal", "distortion", "labels")
SCENES = {"opaque": 0.98, "translucent": 0.5}          # humanoid opacity
TOL = {"rgb_psnr_db": 50.0, "p999_abs": 2e-3, "grad_rel_l2": 2e-2, "hits_rel": 1e-2, "fit_psnr_db": 0.5}


# ----------------------------------------------------------------------------------------------------------- wheels
def slim_wheel(src: Path, dst: Path, keep=KEEP_VARIANTS, plugins=KEEP_PLUGINS) -> list[str]:
    """Copy the mitsuba wheel ``src`` to ``dst`` without the variant modules not in ``keep`` and the plugins not in
    ``plugins`` (and their RECORD lines). Returns the dropped entries."""
    dropped = []
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            name = info.filename
            stem = name.split("/")[-1].split(".")[0]
            if name.count("/") == 1 and name.startswith("mitsuba/") and VARIANT_MODULE.match(stem) \
                    and stem not in keep or name.startswith("mitsuba/plugins/") and stem not in plugins:
                dropped.append(name)
                continue
            data = zin.read(name)
            if name.endswith(".dist-info/RECORD"):
                lines = data.decode().splitlines()
                data = ("\n".join(ln for ln in lines if ln.split(",")[0] not in dropped) + "\n").encode()
            zout.writestr(info, data, compress_type=zipfile.ZIP_DEFLATED)
    return dropped


def wheels(out: Path, python: str) -> int:
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        plat = sum((["--platform", p] for p in ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64",
                                                 "manylinux_2_17_x86_64", "manylinux2014_x86_64")), [])
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:", "--python-version",
               python, "--implementation", "cp", *plat, "-d", tmp, MITSUBA, DRJIT]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode:
            print(r.stdout + r.stderr, file=sys.stderr)
            return r.returncode
        for w in sorted(Path(tmp).glob("*.whl")):
            for old in out.glob(w.name.split("-")[0] + "-*.whl"):
                old.unlink()
            if w.name.startswith("mitsuba-"):
                dropped = slim_wheel(w, out / w.name)
                print(f"{w.name}: {w.stat().st_size / 2**20:.1f} MiB -> {(out / w.name).stat().st_size / 2**20:.1f} "
                      f"MiB ({len(dropped)} variant modules and plugins dropped)")
            else:
                shutil.copy(w, out / w.name)
                print(f"{w.name}: {w.stat().st_size / 2**20:.1f} MiB")
    total = sum(p.stat().st_size for p in out.glob("*.whl"))
    print(f"wheels in {out}: {total / 2**20:.1f} MiB")
    return 0


# ------------------------------------------------------------------------------------------------------ renders
def _scenes():
    import numpy as np

    from lgs_mi.demo import ring_cameras
    from lgs_mi.render import RenderOptions
    from lgs_mi.shapes import humanoid
    from lgs_mi.surfels import SurfelCloud
    cams = ring_cameras(3, 2.2, 128, 50.0, phase=0.3)
    opts = RenderOptions(K=32, background=(1.0, 1.0, 1.0), lowpass_extent=0.004)
    rng = np.random.default_rng(3)
    weights = {c: rng.random((128, 128, 3 if c in ("rgb", "normal") else 1)).astype(np.float32) for c in
               ("rgb", "normal", "depth", "alpha")}
    for name, opacity in SCENES.items():
        yield name, SurfelCloud.concat(humanoid(8000, seed=0, opacity=opacity)), cams, opts, weights


def measure() -> dict:
    """Images, gradients and hit counts of every scene, and the smoke fit, on the active variant."""
    import drjit as dr
    import mitsuba as mi
    import numpy as np

    from lgs_mi.render import render
    res = {}
    for name, cloud, cams, opts, weights in _scenes():
        params = cloud.parameters()
        for t in params.values():
            dr.enable_grad(t)
        loss = mi.Float(0.0)
        hits = 0.0
        for i, cam in enumerate(cams):
            out = render(cloud, cam, opts)
            for c in CHANNELS:
                res[f"{name}/view{i}/{c}"] = np.asarray(getattr(out, c).numpy(), np.float32)
            hits += out.stats["hits_per_ray"] / len(cams)
            for c, w in weights.items():
                loss += dr.mean((getattr(out, c) * mi.TensorXf(w)).array)
            loss += 0.01 * dr.mean(out.distortion.array)
        dr.backward(loss)
        for k, t in params.items():
            res[f"{name}/grad/{k}"] = np.asarray(dr.grad(t).numpy(), np.float32)
        res[f"{name}/hits_per_ray"] = np.float32(hits)
    from lgs_mi.demo import DemoConfig, smoke_fit
    with tempfile.TemporaryDirectory() as tmp:
        fit = smoke_fit(DemoConfig(fit_surfels=4000, fit_iterations=30), Path(tmp))
    res["fit/psnr"] = np.asarray(fit["psnr"], np.float32)
    res["fit/seconds_per_iteration"] = np.float32(fit["seconds_per_iteration"])
    return res


def compare(ref: dict, new: dict) -> tuple[list[dict], bool]:
    import numpy as np
    rows, ok = [], True
    for key in sorted(ref):
        if key.startswith("fit/") or key.endswith("hits_per_ray"):
            continue
        a, b = np.asarray(ref[key], np.float64), np.asarray(new[key], np.float64)
        d = np.abs(a - b)
        row = {"key": key, "max_abs": float(d.max()), "p999_abs": float(np.quantile(d, 0.999))}
        if "/grad/" in key:
            row["rel_l2"] = float(np.linalg.norm(a - b) / max(np.linalg.norm(a), 1e-30))
            row["ok"] = row["rel_l2"] <= TOL["grad_rel_l2"]
        else:
            row["ok"] = row["p999_abs"] <= TOL["p999_abs"]
            if key.endswith("/rgb"):
                row["psnr_db"] = float(-10 * np.log10(max(np.mean(d ** 2), 1e-20)))
                row["ok"] &= row["psnr_db"] >= TOL["rgb_psnr_db"]
        rows.append(row)
        ok &= row["ok"]
    for name in SCENES:
        a, b = float(ref[f"{name}/hits_per_ray"]), float(new[f"{name}/hits_per_ray"])
        rows.append({"key": f"{name}/hits_per_ray", "reference": a, "value": b,
                     "ok": abs(a - b) <= TOL["hits_rel"] * a})
        ok &= rows[-1]["ok"]
    a, b = float(ref["fit/psnr"][-1]), float(new["fit/psnr"][-1])
    rows.append({"key": "fit/final_psnr_db", "reference": a, "value": b, "ok": abs(a - b) <= TOL["fit_psnr_db"],
                 "seconds_per_iteration": float(new["fit/seconds_per_iteration"]),
                 "reference_seconds_per_iteration": float(ref["fit/seconds_per_iteration"])})
    ok &= rows[-1]["ok"]
    return rows, ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("wheels")
    w.add_argument("out", type=Path)
    w.add_argument("--python", default="3.12", help="the GPU machine's Python version (default 3.12)")
    r = sub.add_parser("reference")
    r.add_argument("file", type=Path)
    c = sub.add_parser("check")
    c.add_argument("file", type=Path)
    c.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if a.cmd == "wheels":
        return wheels(a.out, a.python)
    sys.path.insert(0, str(ROOT))
    import numpy as np

    from lgs_mi import backend
    variant = backend.init()
    if a.cmd == "reference":
        res = measure()
        a.file.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(a.file, variant=np.asarray(variant), **res)
        print(f"wrote {a.file} ({variant}; smoke fit {float(res['fit/psnr'][-1]):.2f} dB, "
              f"{1e3 * float(res['fit/seconds_per_iteration']):.0f} ms/iteration)")
        return 0
    if not a.file.is_file():
        print(f"{a.file}: no reference; make it on the llvm machine with `bash benchmarks/gpu.sh prepare`",
              file=sys.stderr)
        return 2
    with np.load(a.file) as z:
        ref = {k: z[k] for k in z.files if k != "variant"}
        ref_variant = str(z["variant"])
    rows, ok = compare(ref, measure())
    for row in rows:
        extra = ", ".join(f"{k} {v:.3g}" for k, v in row.items() if k not in ("key", "ok") and isinstance(v, float))
        print(f"{'ok  ' if row['ok'] else 'FAIL'} {row['key']:<36} {extra}")
    print(f"{variant} vs {ref_variant}: {'PASS' if ok else 'FAIL'} (tolerances {TOL})")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"variant": variant, "reference_variant": ref_variant, "ok": ok,
                                      "tolerances": TOL, "rows": rows}, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
