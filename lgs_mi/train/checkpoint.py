"""A run's checkpoint on disk (``checkpoint.npz``): the parameters and layer labels as arrays, and the training
state (iteration, RNG, history, optimiser moments, densification statistics, the stage's own state).

``load_run`` reads a finished or interrupted run — parameters, labels and its saved config — without building a
stage or a trainer (what the mesh step and the next stage need)."""
from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np


def write_checkpoint(path: Path, params: dict, layers: np.ndarray, state: dict) -> None:
    """Write atomically (a temporary file renamed over the old one)."""
    d = {f"param.{k}": np.asarray(v.numpy()) for k, v in params.items()}
    d["layers"] = np.asarray(layers)
    d["state"] = np.frombuffer(pickle.dumps(state), np.uint8)
    tmp = Path(path).with_name("checkpoint.tmp.npz")
    np.savez(tmp, **d)
    tmp.replace(path)


def read_checkpoint(path: Path) -> tuple:
    """(params {name: float32 array}, layers, state)."""
    try:
        d = np.load(path)
        params = {k[6:]: d[k].astype(np.float32) for k in d.files if k.startswith("param.")}
        layers, state = d["layers"], pickle.loads(d["state"].tobytes())
    except Exception as e:  # a truncated or foreign file
        raise ValueError(f"{path} is damaged or not an lgs-mi checkpoint: {e}") from None
    return params, layers, state


def load_run(run_dir) -> dict:
    """{'config': the saved config dict, 'stage', 'data', 'params', 'layers', 'iteration'} of a run folder."""
    run = Path(run_dir)
    info_p, ck = run / "config.json", run / "checkpoint.npz"
    if not info_p.is_file() or not ck.is_file():
        raise ValueError(f"{run}: not a training run (needs config.json and checkpoint.npz)")
    info = json.loads(info_p.read_text())
    params, layers, state = read_checkpoint(ck)
    return {"config": info["config"], "stage": info.get("stage", "stage1"), "data": info["data"],
            "params": params, "layers": layers, "iteration": state["it"]}


def cloud_from_run(run: dict):
    """The run's surfels as a SurfelCloud (canonical space)."""
    from ..surfels import SurfelCloud
    p = run["params"]
    return SurfelCloud.from_numpy(p["means"], p["quats"], p["log_scales"], p["opacity_logits"], sh=p["sh"],
                                  layers=run["layers"])
