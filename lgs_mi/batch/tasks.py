"""One batch task: one step of one subject, run in a Ray worker by :func:`run_task`.

The task calls the same functions as the single-subject commands (``pipeline.decompose.run_step``,
``dataset.build``, ``pipeline.repose.run_tryon``), so its outputs are theirs, bit for bit on llvm. While it runs it
keeps ``DIR/.tasks/<subject>.<step>.json`` (its pid, start time and attempt): the driver reads it to show what is
running, and a task that finds one left behind knows that its previous attempt died (a killed worker, which Ray
retries) and resumes from that attempt's checkpoint. Its progress lines go to ``DIR/logs/<subject>.log``.

A step that raises returns ``{"error": ...}`` instead of raising (errors of the code are deterministic, so they
are not retried within the call; the next call of the batch tries again); a step whose earlier step failed returns
``{"skipped": ...}`` without running.
"""
from __future__ import annotations

import json
import os
import time
import traceback
from pathlib import Path


def _decompose(step: str, job: dict, out: Path, first: bool, progress) -> dict:
    from ..pipeline.decompose import decompose_config, prepare, run_step
    cfg = decompose_config(job["preset"], job["set"])
    if first:       # the subject's first step in this call: the dataset and the run folder are checked first
        prepare(job["data"], out, cfg, resume=True)
    run_step(job["data"], out, cfg, step, progress, bars=False)
    if step == "mesh":
        m = json.loads((out / "stage1" / "mesh" / "mesh_metrics.json").read_text())
        return {k: m[k] for k in ("garment_iou", "chamfer_mm", "garment_surfels") if k in m}
    if step == "layers":
        m = json.loads((out / "metrics.json").read_text())
        r = {"psnr": m["composite"]["psnr"], "psnr_masked": m["composite"]["psnr_masked"]}
        r.update({k: v for k, v in m.get("layers", {}).items() if k in ("inner_psnr_hidden", "outer_iou")})
        if m.get("body_under_garment"):
            r["body_under_garment_mm"] = 1000 * m["body_under_garment"]["mean_m"]
        return r
    if step == "stage4" and not cfg.stage4.enabled:
        return {"enabled": False}
    m = json.loads((out / step / "metrics.json").read_text())
    return {"psnr": m["final"]["mean"]["psnr"], "psnr_masked": m["final"]["mean"]["psnr_masked"],
            "surfels": m["surfels"], "iterations": m["iterations"]}


def _render(step: str, job: dict, out: Path, first: bool, progress) -> dict:
    from ..dataset.build import dataset_from_scan, dataset_from_spec
    if "spec" in job:
        meta = dataset_from_spec(job["spec"], out, job["res"], job["shading"], where=job["spec"]["name"],
                                 progress=progress, bars=False)
        if not meta["check_ok"]:
            raise ValueError(f"{out}: the dataset check failed: " + "; ".join(meta["problems"]))
    else:
        meta = dataset_from_scan(job["scan"], out, job["res"], job["up"], job["shading"], bars=False)
    return {"views": meta["views"], "resolution": meta["rig"]["resolution"]}


def _tryon(step: str, job: dict, out: Path, first: bool, progress) -> dict:
    from ..pipeline.repose import parse_pose, run_tryon
    m = run_tryon(job["body"], job["garment"], [parse_pose(p) for p in job["poses"]], out, job["views"],
                  job["gifs"], progress=progress)
    return {r["pose"]: round(r["mean"]["psnr_masked"], 3) for r in m["poses"]}


STEPS = {"decompose": _decompose, "render": _render, "tryon": _tryon}


def done_on_disk(kind: str, step: str, folder: Path) -> bool:
    """Whether the output of ``step`` is in the subject's folder (a manifest record of ``done`` is trusted only
    with it)."""
    if kind == "decompose":
        from ..pipeline.decompose import step_done
        return step_done(folder, step)
    return (Path(folder) / ("dataset.json" if kind == "render" else "metrics.json")).is_file()


def run_task(kind: str, step: str, name: str, job: dict, batch_dir: str, first: bool, env: dict, *after) -> dict:
    """Run one step in this worker; ``after``: the results of the subject's earlier steps in this call (Ray hands
    them over once they are ready, which is what orders a subject's steps)."""
    failed = next((a for a in after if "error" in a or "skipped" in a), None)
    if failed is not None:
        first = failed.get("failed_step", failed["step"])
        return {"step": step, "skipped": f"an earlier step failed ({first})", "failed_step": first}
    from .. import backend
    backend.init(env.get("variant"), env.get("threads"))
    root = Path(batch_dir)
    marker = root / ".tasks" / f"{name}.{step}.json"
    attempt = 1
    if marker.is_file():    # a previous attempt of this task in this call died (the driver clears them at start)
        try:
            attempt = int(json.loads(marker.read_text()).get("attempt", 1)) + 1
        except ValueError:
            attempt = 2
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps({"pid": os.getpid(), "started": time.time(), "attempt": attempt}))
    log_p = root / "logs" / f"{name}.log"
    log_p.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log_p, "a") as log:
        def progress(line):
            log.write(f"{time.strftime('%H:%M:%S')} {line}\n")
            log.flush()
        progress(f"[batch] {step} of {name}: attempt {attempt}, pid {os.getpid()}")
        try:
            metrics = STEPS[kind](step, job, root / name, first, progress)
            result = {"step": step, "metrics": metrics}
        except Exception as e:  # noqa: BLE001 — a subject's failure is recorded, never raised into the batch
            progress(traceback.format_exc())
            result = {"step": step, "error": f"{type(e).__name__}: {e}"}
    result.update(seconds=time.perf_counter() - t0, attempt=attempt, pid=os.getpid())
    marker.unlink(missing_ok=True)
    return result
