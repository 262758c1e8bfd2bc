"""``run_stage``: train one stage with periodic held-out evaluation and write its outputs — checkpoint, config.json,
metrics.json, history.json, loss curve, the stage's surfel PLYs and report.html (shared sections: summary, loss
curve, K-buffer saturation, per-view table and images; then the stage's own)."""
from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np


def guard_run_dir(run: Path, resume: bool) -> None:
    from ..outputs import require_folder
    require_folder(run)
    if run.exists() and (run / "checkpoint.npz").is_file() and not resume:
        raise ValueError(f"{run}: holds a run already; use --resume to continue it or choose a new folder")


def refuse_changed_config(run: Path, info: dict) -> None:
    """A resumed run continues with its own settings: refuse a command line that asks for others."""
    p = run / "config.json"
    if not p.is_file():
        raise ValueError(f"{run}: has a checkpoint but no config.json; cannot tell how it was made")
    saved = json.loads(p.read_text())
    now = json.loads(json.dumps(info, default=str))
    if saved.get("data") != now["data"]:
        raise ValueError(f"{run}: the run was made from {saved.get('data')}, not {now['data']}; use a new run folder")
    diff = config_changes(saved.get("config", {}), now["config"])
    if diff:
        raise ValueError(f"{run}: --resume continues a run with its own settings, but this command changes "
                         + ", ".join(f"{k}: {a!r} -> {b!r}" for k, a, b in diff[:8])
                         + "; drop the change or start a new run folder")


def config_changes(a, b, prefix="") -> list:
    """(dotted key, saved, now) for every setting that differs between two saved configs (dicts), retired keys
    (``config.RETIRED``) left out; a key the saved config lacks counts as its ``config.INTRODUCED`` value (for a
    group of settings, a dict: only the keys it names are compared)."""
    from .config import INTRODUCED, RETIRED
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted((set(a) | set(b)) - RETIRED):
            was = a.get(k, INTRODUCED.get(k))
            now = b.get(k)
            if k not in a and isinstance(was, dict) and isinstance(now, dict):
                now = {j: now.get(j) for j in was}
            out += config_changes(was, now, f"{prefix}{k}.")
        return out
    return [] if a == b else [(prefix.rstrip("."), a, b)]


def run_stage(stage, cfg, run_dir, data_dir, resume: bool = False, progress: bool = True,
              title: str | None = None) -> dict:
    from ..report import HtmlReport, write_json
    from ..timing import TIMER
    from .trainer import Trainer
    run = Path(run_dir)
    guard_run_dir(run, resume)
    tr = Trainer(stage, cfg, run, progress=progress)
    info = {"stage": stage.name, "data": str(Path(data_dir).resolve()), "config": asdict(cfg)}
    if resume and (run / "checkpoint.npz").is_file():
        refuse_changed_config(run, info)
        tr.load()
    else:
        write_json(run / "config.json", info)
    evals = tr.evals

    def evaluate():
        with TIMER.phase("evaluation"):
            ev = stage.evaluate(tr.params, tr.layers)
        evals.append({"it": tr.it, **ev["mean"]})
        with TIMER.phase("checkpoint"):
            tr.save()   # the checkpoint holds the evaluation too: a run resumed from it reports the same history

    # a run stopped between a checkpoint at an evaluation point and that evaluation evaluates first
    if 0 < tr.it < cfg.iterations and tr.it % cfg.eval_every == 0 and (not evals or evals[-1]["it"] != tr.it):
        evaluate()
    while tr.it < cfg.iterations:
        nxt = min(cfg.iterations, (tr.it // cfg.eval_every + 1) * cfg.eval_every)
        tr.train(until=nxt)
        if tr.it < cfg.iterations:   # the last iteration's evaluation is the final one, below
            evaluate()
    with TIMER.phase("final evaluation + images"):
        final = stage.evaluate(tr.params, tr.layers, run / "eval")
    if not evals or evals[-1]["it"] != tr.it:
        evals.append({"it": tr.it, **final["mean"]})
    with TIMER.phase("outputs + report"):
        tr.write_history()
        stage.outputs(tr.params, tr.layers, run)
        plot_history(run / "loss.png", tr.history, evals)
        # rays that fill the K-buffer while still transmissive show the background through the subject; when they
        # are common the fit runs away (surfels grow and fade to fill the slots: default at K = 32 fell from 30.6 to
        # 17.5 dB over 600 -> 2,400 iterations, 72 % of hit rays saturated), so the run says so
        tail = tr.history[-max(1, len(tr.history) // 10):]
        saturated = float(np.mean([h.get("saturated", 0.0) for h in tail])) if tail else 0.0
        metrics = {"final": final, "evals": evals, "surfels": int(len(tr.layers)), "seconds": tr.saved_seconds,
                   "iterations": tr.it, "preset": cfg.preset, "guidance": stage.guidance,
                   "saturated_fraction": saturated, **stage.extra_metrics()}
        write_json(run / "metrics.json", metrics)
        rep = HtmlReport(title or f"lgs-mi {stage.name}: {Path(data_dir).name}")
        m = final["mean"]
        rep.p(f"preset {cfg.preset}, {tr.it} iterations, {len(tr.layers)} surfels; held-out PSNR {m['psnr']:.2f} dB "
              f"(masked {m['psnr_masked']:.2f} dB), SSIM {m['ssim']:.4f} (masked {m['ssim_masked']:.4f})")
        rep.p(f"Guidance (SDS prior): {stage.guidance}" + ("" if stage.guidance != "none" else
                                                           " — no diffusion prior guided this run"))
        rep.p(f"Orbit it in the browser: lgs-mi view {run}")
        if saturated > 0.1:
            rep.p(f"WARNING: {100 * saturated:.0f} % of the rays that hit the subject filled the K-buffer "
                  f"(K = {cfg.K}) while still transmissive over the last tenth of training; raise K.")
            if progress:
                print(f"warning: {100 * saturated:.0f} % of hit rays saturated K = {cfg.K}; raise K", file=sys.stderr)
        rep.images([run / "loss.png"], run, ["loss and held-out PSNR"], width=480)
        stage.report(rep, final, run, metrics)
        plot_views(run / "views.png", final["views"])
        rep.images([run / "views.png"], run, ["held-out masked PSNR per view (uncovered: outside train_azimuth)"],
                   width=560)
        rep.table(["view", "PSNR", "SSIM", "PSNR masked", "SSIM masked"],
                  [[r["view"], r["psnr"], r["ssim"], r["psnr_masked"], r["ssim_masked"]] for r in final["views"]])
        shots = sorted((run / "eval").glob("*.png"))
        rep.images(shots, run, [p.stem + ": GT | render | 4×|error|" for p in shots], width=420)
        rep.write(run / "report.html")
    return metrics


def plot_views(path, rows):
    """A bar per held-out view of its masked PSNR; views outside the training azimuths (what guidance inpaints)
    in another colour."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(max(4.0, 0.22 * len(rows) + 1.5), 2.8), dpi=100)
    cov = [r.get("covered", True) for r in rows]
    ax.bar(range(len(rows)), [r["psnr_masked"] for r in rows], color=["tab:blue" if c else "tab:orange" for c in cov])
    ax.set_xticks(range(len(rows)), [r["view"] for r in rows], rotation=90, fontsize=6)
    ax.set_ylabel("masked PSNR (dB)")
    if not all(cov):
        from matplotlib.patches import Patch
        ax.legend(handles=[Patch(color="tab:blue", label="covered"), Patch(color="tab:orange", label="uncovered")],
                  fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_history(path, history, evals):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    it = [h["it"] for h in history]
    ax.plot(it, [h["loss"] for h in history], lw=0.6, color="tab:blue")
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss", color="tab:blue")
    if evals:
        ax2 = ax.twinx()
        ax2.plot([e["it"] for e in evals], [e["psnr_masked"] for e in evals], "o-", color="tab:red")
        ax2.set_ylabel("held-out masked PSNR (dB)", color="tab:red")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
