"""``lgs-mi mesh RUN``: canonical + posed mesh of a stage-1 run, garment vote, coarse garment layer, evaluation."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np


def run_mesh(run_dir, resolution: int = 256, threshold: float = 0.015, progress=print) -> dict:
    import trimesh

    from ..report import write_json
    from ..train.config import stage1_config
    from ..train.stage1 import Stage1
    from ..train.trainer import Trainer
    from .evaluate import garment_iou, geometry_metrics, load_gt_scan
    from .garment import surfels_near, vote_garment
    from .tsdf import extract_mesh
    run = Path(run_dir)
    info_p = run / "config.json"
    if not info_p.is_file() or not (run / "checkpoint.npz").is_file():
        raise ValueError(f"{run}: not a stage-1 run (needs config.json and checkpoint.npz)")
    info = json.loads(info_p.read_text())
    cfg = stage1_config(info["config"]["preset"])
    _restore(cfg, info["config"])
    stage = Stage1(info["data"], cfg)
    tr = Trainer(stage, cfg, run, progress=False)
    tr.load()
    t0 = time.perf_counter()
    cloud = stage.cloud(tr.params, tr.layers)
    progress("  TSDF fusion of the canonical surfels ...")
    v, f, fusion = extract_mesh(cloud, resolution=resolution)
    import mitsuba as mi
    y, _ = stage.poser.pose_points(mi.Point3f(*[mi.Float(v[:, i].astype(np.float32)) for i in range(3)]))
    vp = np.stack([np.asarray(c, np.float64) for c in (y.x, y.y, y.z)], 1)
    out = run / "mesh"
    out.mkdir(exist_ok=True)
    trimesh.Trimesh(v, f, process=False).export(out / "canonical.ply")
    trimesh.Trimesh(vp, f, process=False).export(out / "posed.ply")
    progress("  garment vote over the training views ...")
    garment, seen = vote_garment(vp, f, stage.train)
    gf = f[garment]
    trimesh.Trimesh(vp, gf, process=False).export(out / "garment_posed.ply")
    trimesh.Trimesh(v, gf, process=False).export(out / "garment_canonical.ply")
    near = surfels_near(np.asarray(cloud.means.numpy(), np.float64), v, gf, threshold)
    garment_cloud = cloud.subset(near).with_layer(1) if near.any() else None
    inner_cloud = cloud.subset(~near).with_layer(0) if (~near).any() else None
    if garment_cloud is not None:
        garment_cloud.save_ply(out / "garment_surfels.ply")
    if inner_cloud is not None:
        inner_cloud.save_ply(out / "inner_surfels.ply")
    metrics = {"fusion": fusion, "vertices": int(len(v)), "faces": int(len(f)), "garment_faces": int(garment.sum()),
               "faces_seen": float((seen > 0).mean()), "garment_surfels": int(near.sum()),
               "inner_surfels": int((~near).sum()), "threshold": threshold}
    gt = load_gt_scan(Path(info["data"]))
    if gt is not None:
        metrics.update(geometry_metrics(vp, f, gt[0], gt[1]))
        metrics["garment_iou"] = garment_iou(vp, f, garment, *gt)
    metrics["seconds"] = time.perf_counter() - t0
    write_json(out / "mesh_metrics.json", metrics)
    return metrics


def _restore(cfg, d: dict):
    """Copy saved config values back into the dataclass tree."""
    import dataclasses
    for k, v in d.items():
        cur = getattr(cfg, k)
        if dataclasses.is_dataclass(cur):
            _restore(cur, v)
        else:
            setattr(cfg, k, v)
