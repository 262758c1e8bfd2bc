"""Garment faces by a 3D vote (recipe §1.8): pose the mesh, find which face each training pixel sees with
Mitsuba, read the training label masks, and mark a face garment when at least half of the views that see it say
garment; connected components under ``min_faces`` faces are dropped. The coarse garment layer is then the
stage-1 surfels within ``threshold`` (0.015, LayerGS) of the garment mesh."""
from __future__ import annotations

import numpy as np


def face_ids(vertices, faces, camera):
    """(H,W) index of the face seen at each pixel centre, −1 for background."""
    import drjit as dr
    import mitsuba as mi

    from ..dataset.mitsuba_gt import GTScene
    from ..scan.mesh import TexturedMesh
    sc = GTScene([TexturedMesh("m", vertices, faces, 1, vertex_colors=np.zeros_like(vertices))])
    o, d, _ = camera.rays()
    pi = sc.scene.ray_intersect_preliminary(mi.Ray3f(o, d))
    dr.eval(pi.prim_index)
    ids = np.where(np.asarray(pi.is_valid()), np.asarray(pi.prim_index).astype(np.int64), -1)
    return ids.reshape(camera.height, camera.width)


def vote_garment(vertices, faces, views, garment_label: int = 2, min_faces: int = 25, vote_res: int = 1024):
    """Boolean garment mask over faces from the training views (``View`` objects with labels).

    Face ids are rendered at ``vote_res`` pixels (LayerGS votes at 2048²) so that small faces are seen; the
    label masks are read at the matching pixel (nearest). A face votes once per view."""
    import trimesh

    from ..render.camera import Camera
    seen = np.zeros(len(faces))
    yes = np.zeros(len(faces))
    for v in views:
        c = v.camera
        s = max(1.0, vote_res / max(c.width, c.height))
        hi = Camera(c.fx * s, c.fy * s, c.cx * s, c.cy * s, int(round(c.width * s)), int(round(c.height * s)), c.c2w)
        ids = face_ids(vertices, faces, hi)
        yy, xx = np.nonzero(ids >= 0)
        lab = v.labels[np.minimum((yy / s).astype(int), c.height - 1), np.minimum((xx / s).astype(int), c.width - 1)]
        f_ids = ids[yy, xx]
        # one vote per face and view: the majority of that face's pixels in this view
        cnt = np.bincount(f_ids, minlength=len(faces))
        g = np.bincount(f_ids, weights=(lab == garment_label).astype(float), minlength=len(faces))
        hit = cnt > 0
        seen[hit] += 1
        yes[hit] += (g[hit] >= 0.5 * cnt[hit])
    garment = (seen > 0) & (yes >= 0.5 * seen)
    idx = np.nonzero(garment)[0]
    if len(idx):
        comps = trimesh.graph.connected_components(trimesh.graph.face_adjacency(faces[idx]), nodes=np.arange(len(idx)))
        keep = np.zeros(len(faces), bool)
        for c in comps:
            if len(c) >= min_faces:
                keep[idx[c]] = True
        garment = keep
    return garment, seen


def surfels_near(points: np.ndarray, vertices, faces, threshold: float = 0.015, samples: int = 500000):
    """Which points lie within ``threshold`` of the mesh (nearest of ``samples`` area samples, as LayerGS)."""
    import trimesh
    from scipy.spatial import cKDTree
    if len(faces) == 0:
        return np.zeros(len(points), bool)
    s, _ = trimesh.sample.sample_surface(trimesh.Trimesh(vertices, faces, process=False), samples, seed=0)
    d, _ = cKDTree(s).query(points)
    return d < threshold


def layer_faces(vertices, faces, means, layers, layer: int = 1, k: int = 8, min_faces: int = 25) -> np.ndarray:
    """Faces of a composite mesh that belong to ``layer``: most of the ``k`` surfels nearest to the face's centre
    carry that label; components under ``min_faces`` faces are dropped.

    This is how the outer layer's mesh is taken: a garment worn over a body is one sheet, seen only from outside.
    The TSDF of the outer surfels alone sees the hollow garment through its openings and closes it into a slab
    whose inner wall lies inside the body (measured on the demo's t-shirt: 45 % of its vertices inside the inner
    layer's mesh, down to 10 cm); the composite's TSDF has only the outer surface there."""
    import trimesh
    from scipy.spatial import cKDTree
    f = np.asarray(faces, np.int64)
    _, idx = cKDTree(np.asarray(means, np.float64)).query(np.asarray(vertices, np.float64)[f].mean(1), k=k)
    mine = (np.asarray(layers)[idx.reshape(len(f), -1)] == layer).mean(1) > 0.5
    sel = np.nonzero(mine)[0]
    keep = np.zeros(len(f), bool)
    if len(sel):
        comps = trimesh.graph.connected_components(trimesh.graph.face_adjacency(f[sel]), nodes=np.arange(len(sel)))
        for c in comps:
            if len(c) >= min_faces:
                keep[sel[c]] = True
    return keep


def submesh(vertices, faces, keep: np.ndarray):
    """(vertices, faces) of the faces ``keep`` with unused vertices removed."""
    f = np.asarray(faces, np.int64)[keep]
    vid, inv = np.unique(f, return_inverse=True)
    return np.asarray(vertices)[vid], inv.reshape(-1, 3)
