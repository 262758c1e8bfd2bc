"""``lgs-mi decompose DATASET -o RUN``: the whole layered decomposition — stage 1 → mesh + garment vote → stage 2 →
stage 3 → stage 4 (both layers refined together; ``stage4.enabled=false`` leaves it out) — each in its own sub-folder
with checkpoints, then the layers, their meshes, the evaluation against the
dataset's ground truth and a report.

```
RUN/decompose.json                 dataset hash, preset, the resolved configuration (checked on --resume)
RUN/stage1/  (+ mesh/)             stage 1 run and its mesh, garment vote, coarse garment
RUN/stage2/  RUN/stage3/           the inner and the outer stage (checkpoint, metrics, report each)
RUN/stage4/                        both layers refined together (when enabled)
RUN/layers/{inner,outer,composite}_{canonical,posed}.ply   surfels (2DGS layout + layer)
RUN/layers/{inner,outer}_mesh.ply  canonical meshes: TSDF of the inner surfels; the garment sheet of the composite's TSDF
RUN/layers/{inner,outer}_mesh_skin.npz   their skinning weights as reposing uses them (top 8 bones per vertex; mesh.skinning)
RUN/metrics.json  RUN/report.html  RUN/eval/   RUN/timings.json (wall seconds per step)
```
A stage counts as finished when its ``metrics.json`` exists (``step_done``); ``--resume`` skips finished stages and
continues the interrupted one from its last checkpoint. ``prepare`` and ``run_step`` are the same steps one at a
time, for ``lgs-mi batch`` (one task per subject and step). A RUN made from another dataset, or with another configuration, is
refused.
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..outputs import mark, require_folder
from ..schema import merge, ranged
from ..train.config import Stage1Config, Stage2Config, Stage3Config, Stage4Config, stage_config

STAGES = ("stage1", "stage2", "stage3", "stage4")
MESH_RESOLUTION = {"quick": 192, "default": 256, "paper": 512}


@dataclass
class DecomposeConfig:
    preset: str = ranged("default", choices=("quick", "default", "paper"))
    stage1: Stage1Config = field(default_factory=Stage1Config)
    stage2: Stage2Config = field(default_factory=Stage2Config)
    stage3: Stage3Config = field(default_factory=Stage3Config)
    stage4: Stage4Config = field(default_factory=Stage4Config)
    mesh_resolution: int = ranged(256, lo=32, hi=1024)  # TSDF resolution of the stage-1 mesh and the layer meshes
    garment_threshold: float = ranged(0.015, lo=0.0, lo_open=True)  # coarse garment: stage-1 surfels within this of the garment mesh (m)


def decompose_config(preset: str = "default", overrides=()) -> DecomposeConfig:
    """The preset for every stage, then ``stageN.key=value`` overrides (and ``mesh_resolution=``,
    ``garment_threshold=``)."""
    per = {s: [] for s in STAGES}
    top = {}
    for ov in overrides:
        if "=" not in ov:
            raise ValueError(f"override {ov!r}: expected key=value")
        key, val = ov.split("=", 1)
        head, _, rest = key.partition(".")
        if head in per and rest:
            per[head].append(f"{rest}={val}")
        elif key in ("mesh_resolution", "garment_threshold"):
            top[key] = val
        else:
            raise ValueError(f"override {ov!r}: expected stageN.KEY=V (N = 1 to 4), mesh_resolution=N or "
                             f"garment_threshold=M")
    cfg = DecomposeConfig(preset=preset, **{s: stage_config(s, preset, overrides=per[s], named=f"{s}.")
                                            for s in STAGES})
    cfg.mesh_resolution = MESH_RESOLUTION.get(preset, 256)
    for k, v in top.items():
        merge(cfg, {k: v}, f"--set {k}={v}", text=True)
    return cfg


STEPS = ("stage1", "mesh", "stage2", "stage3", "stage4", "layers")   # what ``run_step`` runs, in order


def _finished(d: Path) -> bool:
    return (d / "metrics.json").is_file()


def step_done(run_dir, name: str) -> bool:
    """Whether step ``name`` of the decomposition in ``run_dir`` has finished (its results are written)."""
    run = Path(run_dir)
    if name == "mesh":
        return (run / "stage1" / "mesh" / "mesh_metrics.json").is_file()
    if name == "layers":
        return _finished(run) and (run / "layers" / "composite_canonical.ply").is_file()
    if name == "stage4" and not stage4_enabled(run):
        return True
    return _finished(run / name)


def stage4_enabled(run_dir) -> bool:
    """Whether the decomposition in ``run_dir`` refines its layers in stage 4 (``decompose.json``; a run made
    before stage 4 existed does not)."""
    p = Path(run_dir) / "decompose.json"
    return bool(json.loads(p.read_text())["config"].get("stage4", {}).get("enabled", False)) if p.is_file() else False


def prepare(data_dir, run_dir, cfg: DecomposeConfig, resume: bool = False) -> None:
    """Check the dataset and the run folder before any stage starts, and write ``decompose.json``: a RUN made from
    another dataset or with another configuration is refused; an existing one only with ``resume``."""
    from ..report import write_json
    from ..train.data import load_dataset
    data, run = Path(data_dir), Path(run_dir)
    load_dataset(data, test_limit=1)       # bad input first: the dataset is checked before any stage starts
    from ..guidance.hook import check_prior
    from ..train.stages.joint import check_config
    check_config(cfg.stage4)
    for name, stage in (("stage1", cfg.stage1), ("stage2", cfg.stage2), ("stage3", cfg.stage3)):
        g = stage.guidance                 # and every stage's prior weights (stage 2's would fail after stage 1)
        try:
            check_prior(g)                 # nothing to check for prior=none
        except FileNotFoundError as e:
            raise ValueError(f"{name}.guidance.prior={g.prior}: {e}") from None
    meta_p = data / "dataset.json"
    dataset_id = json.loads(meta_p.read_text()).get("hash") if meta_p.is_file() else None
    saved = {"dataset": dataset_id, "data": str(data.resolve()), "preset": cfg.preset,
             "config": dataclasses.asdict(cfg)}
    require_folder(run)
    info_p = run / "decompose.json"
    if info_p.is_file():
        old = json.loads(info_p.read_text())
        if not resume:
            raise ValueError(f"{run}: holds a decomposition already; use --resume to continue it or choose a new folder")
        if old.get("dataset") != dataset_id:
            raise ValueError(f"{run}: was made from another dataset ({old.get('dataset')}, this one {dataset_id}); "
                             f"use a new run folder")
        from ..train.run import config_changes
        diff = config_changes(json.loads(json.dumps(old["config"])), json.loads(json.dumps(saved["config"])))
        if diff:
            old4 = "stage4" not in old["config"]
            raise ValueError(f"{run}: was made with another configuration (preset {old.get('preset')}: "
                             + ", ".join(f"{k}: {a!r} -> {b!r}" for k, a, b in diff[:6])
                             + "); resume it with the same --preset and --set values"
                             + (" (it was made before stage 4 existed: add --set stage4.enabled=false)" if old4 else "")
                             + ", or use a new run folder")
    elif run.exists() and any(run.iterdir()):
        raise ValueError(f"{run}: exists and is not a decomposition; choose a new folder")
    mark(run, "decomposition")
    write_json(info_p, saved)


def run_step(data_dir, run_dir, cfg: DecomposeConfig, name: str, progress=print, bars: bool = True) -> float:
    """Run (or resume from its checkpoint) one step of a prepared decomposition; its wall seconds (also kept in
    ``RUN/timings.json``, which the layers step reports as ``stage_seconds``)."""
    from ..report import write_json
    data, run = Path(data_dir), Path(run_dir)
    d1 = run / "stage1"
    if name == "stage4" and not cfg.stage4.enabled:
        progress("[decompose] stage4: off (stage4.enabled=false)")
        return 0.0
    s0 = time.perf_counter()
    if name in STAGES:
        again = (run / name / "checkpoint.npz").is_file()
        progress(f"[decompose] {name}" + (" (resumed from its checkpoint)" if again else ""))
    if name == "stage1":
        from ..train.stages.whole import run_stage1
        run_stage1(data, d1, cfg.stage1, resume=again, progress=bars)
    elif name == "mesh":
        from .mesh import run_mesh
        progress(f"[decompose] mesh + garment vote of stage 1 (TSDF {cfg.mesh_resolution})")
        run_mesh(d1, cfg.mesh_resolution, cfg.garment_threshold, progress=progress)
    elif name in ("stage2", "stage3", "stage4"):
        from ..train.run import run_stage
        what = {"stage2": "inner layer", "stage3": "outer layer", "stage4": "both layers together"}[name]
        run_stage(build_stage(name, data, run, getattr(cfg, name)), getattr(cfg, name), run / name, data, again,
                  bars, f"lgs-mi stage {name[-1]} ({what}): {data.name}")
    elif name == "layers":
        from .layers import write_layers
        progress("[decompose] layers, layer meshes, evaluation against the ground truth")
        metrics = write_layers(data, run, cfg, progress)
        metrics["stage_seconds"] = _timings(run)
        metrics["seconds"] = sum(json.loads((run / s / "metrics.json").read_text())["seconds"] for s in STAGES
                                 if _finished(run / s))
        write_json(run / "metrics.json", metrics)
    else:
        raise ValueError(f"decompose: no step {name!r}; steps: {STEPS}")
    seconds = time.perf_counter() - s0
    if name != "layers":
        write_json(run / "timings.json", {**_timings(run), name: seconds})
    return seconds


def build_stage(name: str, data_dir, run_dir, cfg):
    """The stage object of step ``name`` (stage1 … stage4) of the decomposition in ``run_dir``, with ``cfg`` that
    stage's config; stages 2–4 read the earlier stages' folders there (stage 1 reads none: ``run_dir`` may be
    None)."""
    data = Path(data_dir)
    if name == "stage1":
        from ..train.stages.whole import Stage1
        return Stage1(data, cfg)
    if run_dir is None:
        raise ValueError(f"decompose: {name} needs the run folder of the stages before it")
    run = Path(run_dir)
    d1, d2, d3 = run / "stage1", run / "stage2", run / "stage3"
    if name == "stage2":
        from ..train.stages.inner import Stage2
        return Stage2(data, cfg, d1)
    if name == "stage3":
        from ..train.stages.outer import Stage3
        return Stage3(data, cfg, d1, d2)
    if name == "stage4":
        from ..train.stages.joint import Stage4
        return Stage4(data, cfg, d1, d2, d3)
    raise ValueError(f"decompose: no stage {name!r}; stages: {STAGES}")


def _timings(run: Path) -> dict:
    """Wall seconds per step so far: ``timings.json``, or the ``stage_seconds`` of a run made before it existed."""
    p, m = run / "timings.json", run / "metrics.json"
    if p.is_file():
        return json.loads(p.read_text())
    return json.loads(m.read_text()).get("stage_seconds", {}) if m.is_file() else {}


def run_decompose(data_dir, run_dir, cfg: DecomposeConfig, resume: bool = False, progress=print,
                  bars: bool = True) -> dict:
    """Run (or resume) the decomposition; ``progress`` takes one line per step, ``bars`` shows training bars."""
    from ..report import write_json
    run = Path(run_dir)
    prepare(data_dir, run, cfg, resume)
    t0 = time.perf_counter()
    for name in STEPS:
        # the layers are written again at every call; run_step says that a stage 4 that is off is off
        if name != "layers" and step_done(run, name) and (name != "stage4" or cfg.stage4.enabled):
            progress(f"[decompose] {name}: finished, skipped")
            continue
        run_step(data_dir, run, cfg, name, progress, bars)
    metrics = json.loads((run / "metrics.json").read_text())
    metrics["wall_seconds_this_call"] = time.perf_counter() - t0
    write_json(run / "metrics.json", metrics)
    return metrics
