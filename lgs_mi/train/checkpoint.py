"""A run's checkpoint on disk (``checkpoint.npz``): the parameters and layer labels as arrays, and the training
state (iteration, RNG, history, evaluations, optimiser moments, densification statistics, the stage's own state)
as JSON (``state.json`` entry) whose arrays and byte strings are further entries (``state.N``). No pickle: the file
is read with ``allow_pickle=False``, so a run folder from elsewhere cannot execute code.

``load_run`` reads a finished or interrupted run — parameters, labels and its saved config — without building a
stage or a trainer (what the mesh step and the next stage need)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

FORMAT = 2   # 1: the state was a pickle (refused now)


def _encode(obj, arrays: list, where: str):
    if isinstance(obj, np.ndarray):
        arrays.append(obj)
        return {"__array__": len(arrays) - 1}
    if isinstance(obj, (bytes, bytearray)):
        arrays.append(np.frombuffer(bytes(obj), np.uint8))
        return {"__bytes__": len(arrays) - 1}
    if isinstance(obj, dict):
        if not all(isinstance(k, str) for k in obj):
            raise TypeError(f"checkpoint state {where}: keys must be strings")
        return {k: _encode(v, arrays, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_encode(v, arrays, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"checkpoint state {where}: cannot store a {type(obj).__name__} (JSON values and arrays only)")


def _decode(obj, d):
    if isinstance(obj, dict):
        if set(obj) == {"__array__"}:
            return d[f"state.{obj['__array__']}"]
        if set(obj) == {"__bytes__"}:
            return d[f"state.{obj['__bytes__']}"].tobytes()
        return {k: _decode(v, d) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_decode(v, d) for v in obj]
    return obj


def write_checkpoint(path: Path, params: dict, layers: np.ndarray, state: dict) -> None:
    """Write atomically (a temporary file renamed over the old one)."""
    d = {f"param.{k}": np.asarray(v.numpy()) for k, v in params.items()}
    d["layers"] = np.asarray(layers)
    arrays: list = []
    doc = {"format": FORMAT, "state": _encode(state, arrays, "state")}
    d["state.json"] = np.frombuffer(json.dumps(doc).encode(), np.uint8)
    d.update({f"state.{i}": a for i, a in enumerate(arrays)})
    tmp = Path(path).with_name("checkpoint.tmp.npz")
    np.savez(tmp, **d)
    tmp.replace(path)


def read_checkpoint(path: Path) -> tuple:
    """(params {name: float32 array}, layers, state)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as d:
            if "state.json" not in d.files:
                raise ValueError("no state.json entry (an older pickle checkpoint, or not an lgs-mi checkpoint)")
            doc = json.loads(d["state.json"].tobytes().decode())
            if doc.get("format") != FORMAT:
                raise ValueError(f"format {doc.get('format')!r}, this version reads {FORMAT}")
            params = {k[6:]: d[k].astype(np.float32) for k in d.files if k.startswith("param.")}
            layers, state = d["layers"], _decode(doc["state"], {k: d[k] for k in d.files if k.startswith("state.")})
    except Exception as e:  # a truncated or foreign file
        raise ValueError(f"{path.name} is damaged or not an lgs-mi checkpoint ({path}): {e}") from None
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
