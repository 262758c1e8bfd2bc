"""The paper's ablations of the decomposition on one dataset, from one stage 1: the full decomposition, without
dummy-body guidance (``stage2.dummy=false``), without the scale constraint (``stage3.scale_clip=none``), stages 2
and 3 warm-started from stage 1's surfels of their layer (``warm_start``, not in the paper), and stage 2
alone (the inner layer with the coarse garment; every decomposition's metrics.json has it as ``stage2_only``).
On request (``--variants``), three more not in the paper: the inner surfels kept 5 mm under the garment mesh
(``under_garment``), and that at 2 mm with the opacities of the inner surfels no view sees left to the dummy
render (``hold_unseen``); stage 3 with 4,000 outer surfels (``outer_4000``: the quick preset's until 2026-12-22,
half of its 8,000 now).
Every variant shares the base run's stage 1 and mesh (copied), and its stage 2 too where only stage 3's settings
differ (stages are deterministic: the same config and inputs give the same bits), so the stages that differ are
all that differ; all use the same seeds. Prints one table and writes it as JSON. Not a test.

  .venv/bin/python benchmarks/decompose_ablation.py DATASET -o OUT [--preset quick] [--set stageN.K=V ...]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {"full": [], "no_dummy": ["stage2.dummy=false"], "no_scale_clip": ["stage3.scale_clip=none"],
            "warm_start": ["stage2.warm_start=true", "stage3.warm_start=true"],
            "under_garment": ["stage2.under_garment=0.005"],
            "hold_unseen": ["stage2.unseen_opacity=dummy", "stage2.under_garment=0.002"],
            "outer_4000": ["stage3.surfels=4000"]}
DEFAULT = ["full", "no_dummy", "no_scale_clip", "warm_start"]    # the others on request (--variants)


def _row(name, m):
    L, b, o = m["layers"], m.get("body_under_garment", {}), m.get("outer_to_gt_garment", {})
    return {"variant": name, "recomposition_masked_psnr": m["composite"]["psnr_masked"],
            "inner_hidden_psnr": L.get("inner_psnr_hidden"), "inner_hidden_ssim": L.get("inner_ssim_hidden"),
            "outer_psnr": L.get("outer_psnr"), "outer_iou": L.get("outer_iou"),
            "body_error_mean_m": b.get("mean_m"), "body_error_std_m": b.get("std_m"), "body_error_max_m": b.get("max_m"),
            "outer_to_gt_median_m": o.get("median_m"), "outer_to_gt_p99_m": o.get("p99_m")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data")
    ap.add_argument("-o", "--out", required=True)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--set", nargs="*", default=[])
    ap.add_argument("--variants", nargs="*", default=DEFAULT, choices=list(VARIANTS))
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from lgs_mi.pipeline.decompose import decompose_config, run_decompose
    from lgs_mi.report import write_json
    out = Path(a.out)
    base = out / "full"
    base_cfg = decompose_config(a.preset, a.set)
    m_full = run_decompose(a.data, base, base_cfg, resume=base.exists())
    rows = []
    for name in a.variants:
        run = out / name
        cfg = decompose_config(a.preset, list(a.set) + VARIANTS[name])
        if name != "full" and not run.exists():
            run.mkdir(parents=True)
            shutil.copytree(base / "stage1", run / "stage1")
            # everything but stage 3 as the base (stage 2 reads stage 1's mesh too): the base's finished stage 2
            # is this variant's (its seconds then count in the variant's total, not in its stage_seconds)
            if dataclasses.replace(cfg, stage3=base_cfg.stage3) == base_cfg \
                    and (base / "stage2" / "metrics.json").is_file():
                shutil.copytree(base / "stage2", run / "stage2")
            info = json.loads((base / "decompose.json").read_text())
            info["config"] = dataclasses.asdict(cfg)
            write_json(run / "decompose.json", info)
        m = m_full if name == "full" else run_decompose(a.data, run, cfg, resume=True)
        rows.append(_row(name, m))
        if name == "full":
            s2 = m["stage2_only"]
            rows.append({"variant": "stage2_only", "recomposition_masked_psnr": s2["composite"]["psnr_masked"],
                         "inner_hidden_psnr": m["layers"].get("inner_psnr_hidden"),
                         "outer_psnr": s2["outer"].get("outer_psnr"), "outer_iou": s2["outer"].get("outer_iou")})
    write_json(out / "ablation.json", rows)
    keys = list(_row("", {"composite": {"psnr_masked": 0}, "layers": {}}))
    print("  ".join(f"{k:>14.14}" for k in keys))
    for r in rows:
        print("  ".join(f"{r.get(k):>14.4f}" if isinstance(r.get(k), float) else f"{str(r.get(k, '–')):>14.14}"
                        for k in keys))
    return 0


if __name__ == "__main__":
    sys.exit(main())
