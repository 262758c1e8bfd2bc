"""``lgs-mi mesh RUN``: canonical + posed mesh of a stage-1 run, garment vote, coarse garment layer, evaluation."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np


def run_mesh(run_dir, resolution: int = 256, threshold: float = 0.015, progress=print) -> dict:
    import trimesh

    from ..report import write_json
    from ..train.checkpoint import cloud_from_run, load_run
    from ..train.config import restore_config, stage_config
    from ..train.context import SubjectContext
    from ..mesh.evaluate import garment_iou, geometry_metrics, load_gt_scan
    from ..mesh.garment import surfels_near, vote_garment
    from ..mesh.tsdf import extract_mesh
    run = Path(run_dir)
    info = load_run(run)
    if info["stage"] != "stage1":
        raise ValueError(f"{run}: a {info['stage']} run; 'lgs-mi mesh' meshes a stage-1 run")
    cfg = restore_config(stage_config("stage1", info["config"]["preset"]), info["config"])
    ctx = SubjectContext(info["data"], cfg)
    t0 = time.perf_counter()
    cloud = cloud_from_run(info)
    progress("  TSDF fusion of the canonical surfels ...")
    v, f, fusion = extract_mesh(cloud, resolution=resolution)
    vp = ctx.poser.pose_numpy(v)
    out = run / "mesh"
    out.mkdir(exist_ok=True)
    trimesh.Trimesh(v, f, process=False).export(out / "canonical.ply")
    trimesh.Trimesh(vp, f, process=False).export(out / "posed.ply")
    progress("  garment vote over the training views ...")
    garment, seen = vote_garment(vp, f, ctx.train)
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

