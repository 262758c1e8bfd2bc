"""Geometry evaluation against the dataset's GT scan: Chamfer distance and F-score (5 mm, 10 mm) between area
samples of the two surfaces, mean normal angle to the nearest GT face, and the IoU (by area) of the voted
garment faces against the GT labels transferred by nearest GT face."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _samples(v, f, n, seed=0):
    import trimesh
    m = trimesh.Trimesh(v, f, process=False)
    p, fid = trimesh.sample.sample_surface(m, n, seed=seed)
    return p, fid, m


def geometry_metrics(v, f, gt_v, gt_f, n: int = 100000, dense: int = 1000000) -> dict:
    """Distances from ``n`` area samples of one surface to ``dense`` samples of the other, both ways. The dense
    side stands in for the surface: its sample spacing leaves a floor of about 0.5·sqrt(area/dense) (~0.7 mm for
    a body at 1M samples) in every distance."""
    from .nearest import nearest
    a, fa, ma = _samples(v, f, n)
    b, fb, mb = _samples(gt_v, gt_f, n, seed=1)
    a_dense, _, _ = _samples(v, f, dense, seed=2)
    b_dense, fbd, _ = _samples(gt_v, gt_f, dense, seed=3)
    da, ia = nearest(b_dense, a)
    db, _ = nearest(a_dense, b)
    fb = fbd
    out = {"chamfer_mm": float(500 * (da.mean() + db.mean())), "accuracy_mm": float(1000 * da.mean()),
           "completeness_mm": float(1000 * db.mean())}
    for t in (0.005, 0.01):
        p, r = (da < t).mean(), (db < t).mean()
        out[f"fscore_{int(t * 1000)}mm"] = float(2 * p * r / max(p + r, 1e-12))
    na, nb = ma.face_normals[fa], mb.face_normals[fb][ia]
    out["normal_error_deg"] = float(np.degrees(np.arccos(np.clip(np.abs((na * nb).sum(1)), 0, 1))).mean())
    return out


def garment_iou(v, f, garment_faces, gt_v, gt_f, gt_labels, garment_label: int = 2) -> float:
    from scipy.spatial import cKDTree
    import trimesh
    c = v[f].mean(1)
    gt_c = gt_v[gt_f].mean(1)
    _, idx = cKDTree(gt_c).query(c)
    gt_g = gt_labels[idx] == garment_label
    area = trimesh.Trimesh(v, f, process=False).area_faces
    inter = area[gt_g & garment_faces].sum()
    union = area[gt_g | garment_faces].sum()
    return float(inter / max(union, 1e-12))


def load_gt_scan(dataset: Path, pose: str = "posed"):
    """(vertices, faces, face labels) of the dataset's GT scan in the ``'posed'`` or ``'canonical'`` pose, or None."""
    import trimesh
    p = Path(dataset) / "gt" / "meshes" / pose / "scan.ply"
    if not p.is_file():
        return None
    m = trimesh.load(p, process=False)
    lab = np.load(p.with_suffix(".labels.npz"))["face_labels"]
    return np.asarray(m.vertices), np.asarray(m.faces), lab
