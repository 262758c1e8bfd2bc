"""Garment faces by a 3D vote (recipe §1.8): pose the mesh, find which face each training pixel sees with
Mitsuba, read the training label masks, and mark a face garment when at least half of the views that see it say
garment; connected components under ``min_faces`` faces are dropped. The coarse garment layer is then the
stage-1 surfels within ``threshold`` (0.015, LayerGS) of the garment mesh."""
from __future__ import annotations

import numpy as np

from .nearest import nearest, query, tree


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


PUSH_EPS = 1e-6         # SurfaceSamples.push_under: a point this close to the depth is at it (m)
# SurfaceSamples.keep_behind (stage 4's behind_outer, try-on's new body under its garment): points within this of
# the garment mesh (m) ... whose offset from the nearest sample is along its normal but for this (m) ... and the
# covering layer's depth over such a point: that layer's footprints within this of the point's (m)
BEHIND_REACH = 0.03
BEHIND_FOOT = 0.005
BEHIND_RADIUS = 0.01


class SurfaceSamples:
    """Dense area samples of a mesh with their faces' normals: the nearest sample stands for the nearest surface
    point (as LayerGS measures distance to the garment mesh). ``samples`` fixes the spacing, sqrt(area / samples):
    about 2 mm for a garment of 1 m² and 200,000 samples."""

    def __init__(self, vertices, faces, samples: int = 200000, seed: int = 0):
        import trimesh
        if len(faces) == 0:
            raise ValueError("SurfaceSamples: the mesh has no face")
        m = trimesh.Trimesh(vertices, faces, process=False)
        self.points, fid = trimesh.sample.sample_surface(m, samples, seed=seed)
        self.normals = np.asarray(m.face_normals)[fid]
        self.tree = tree(self.points)

    def distance(self, x: np.ndarray) -> np.ndarray:
        return query(self.tree, x)[0]

    def push_under(self, x: np.ndarray, depth: float, reach: float, foot: float, passes: int = 8) -> tuple:
        """Points within ``reach`` of the surface whose offset from the nearest sample is along its normal (the
        rest, ``foot``, under that: the point lies over the surface, not beyond its boundary) and that are less
        than ``depth`` under it (signed along the normal, which points out) are moved along the normal to
        ``depth`` under it. A moved point can lie over another sample then (a curved or folded surface), so the
        moved ones are tested again, ``passes`` times in all; one within ``PUSH_EPS`` of the depth counts as there
        (float rounding). Returns (moved points, which moved)."""
        out = np.array(x, np.float64)
        moved = np.zeros(len(out), bool)
        todo = np.arange(len(out))
        for _ in range(passes):
            s, _, n, near = self.offsets(out[todo], reach, foot)
            sel = near & (s > PUSH_EPS - depth)
            todo, n, s = todo[sel], n[sel], s[sel]
            if not len(todo):
                break
            out[todo] -= (s + depth)[:, None] * n
            moved[todo] = True
        return out, moved

    def offsets(self, x: np.ndarray, reach: float, foot: float) -> tuple:
        """(signed offset along the nearest sample's normal, footprint = the point moved onto that sample's tangent
        plane, that normal, which points count) of each point: those within ``reach`` of the surface whose offset
        from the nearest sample is along its normal but for ``foot`` (over the surface, not beyond its boundary, as
        ``push_under``); offset 0, footprint inf for the others."""
        x = np.asarray(x, np.float64)
        # the bounded search is 3x faster: points farther than ``reach`` get d = inf
        d, i = query(self.tree, x, distance_upper_bound=reach)
        near = d < reach
        n = np.zeros_like(x)
        n[near] = self.normals[i[near]]
        v = np.where(near[:, None], x - self.points[np.minimum(i, len(self.points) - 1)], 0.0)
        s = np.einsum("ij,ij->i", v, n)
        near &= np.linalg.norm(v - s[:, None] * n, axis=1) < foot
        s = np.where(near, s, 0.0)
        foot_pt = np.where(near[:, None], x - s[:, None] * n, np.inf)
        return s, foot_pt, n, near

    def keep_behind(self, x: np.ndarray, over: np.ndarray, margin: float, reach: float = BEHIND_REACH,
                    foot: float = BEHIND_FOOT, radius: float = BEHIND_RADIUS, min_over: int = 3, k: int = 16,
                    facing: np.ndarray | None = None, depth: str = "median") -> tuple:
        """Points ``x`` kept ``margin`` behind the layer ``over`` (both as ``offsets`` counts them): where at least
        ``min_over`` of the ``k`` points of ``over`` nearest a point's footprint have their footprints within
        ``radius`` of it, their offsets along the normal give that layer's depth there, and a point less than
        ``margin`` under that depth is moved along the normal to ``margin`` under it. ``depth``: ``"median"`` of those
        offsets (stage 4: a stray surfel in front or behind changes nothing) or the ``"deepest"`` (try-on: every one
        of them then lies in front of the point). The depths are the layer's own, so the rule holds wherever that
        layer lies against this surface (over it or under it). ``facing`` ((N,3), optional): the points' own outward
        normals; a point whose normal faces away from the surface's (another limb in front of it, seen from inside)
        stays. One pass (a moved point may lie over another sample then; the next call moves it again). Returns
        (points, which moved)."""
        if depth not in ("median", "deepest"):
            raise ValueError(f"SurfaceSamples.keep_behind: depth 'median' or 'deepest', got {depth!r}")
        out = np.array(x, np.float64)
        s, fp, n, near = self.offsets(out, reach, foot)
        if facing is not None:
            near &= np.einsum("ij,ij->i", np.asarray(facing, np.float64), n) > 0.0
        so, fo, _, near_o = self.offsets(over, reach, foot)
        moved = np.zeros(len(out), bool)
        if not near.any() or near_o.sum() < min_over:
            return out, moved
        so, fo = so[near_o], fo[near_o]
        idx = np.nonzero(near)[0]
        d, j = nearest(fo, fp[idx], k=min(k, len(fo)), distance_upper_bound=radius)
        d, j = d.reshape(len(idx), -1), j.reshape(len(idx), -1)
        hit = d < radius
        offs = np.where(hit, so[np.minimum(j, len(so) - 1)], np.nan)
        enough = hit.sum(1) >= min_over
        ref = np.full(len(idx), np.inf)
        ref[enough] = (np.nanmedian if depth == "median" else np.nanmin)(offs[enough], axis=1) - margin
        sel = s[idx] > ref + PUSH_EPS
        idx = idx[sel]
        out[idx] -= (s[idx] - ref[sel])[:, None] * n[idx]
        moved[idx] = True
        return out, moved


def surfels_near(points: np.ndarray, vertices, faces, threshold: float = 0.015, samples: int = 500000):
    """Which points lie within ``threshold`` of the mesh (nearest of ``samples`` area samples, as LayerGS)."""
    if len(faces) == 0:
        return np.zeros(len(points), bool)
    return SurfaceSamples(vertices, faces, samples).distance(points) < threshold


def layer_faces(vertices, faces, cloud, layer: int = 1, views: int = 24, res: int = 256, resolution: int = 256,
                min_faces: int = 25) -> np.ndarray:
    """Faces of a composite mesh that belong to ``layer``, by the garment vote (``vote_garment``) over the cloud's
    own label renders from a sphere of ``views`` cameras: a pixel votes ``layer`` where that layer's weight is the
    largest of the layers' and the render is opaque (alpha > 0.5).

    This is how the outer layer's mesh is taken: a garment worn over a body is one sheet, seen only from outside.
    The TSDF of the outer surfels alone sees the hollow garment through its openings and closes it into a slab
    whose inner wall lies inside the body (measured on the demo's t-shirt: 45 % of its vertices inside the inner
    layer's mesh, down to 10 cm). A vote by the labels of the 8 nearest surfels was patchy under a tight garment
    (the MakeHuman sports suit: holes all over the legs), where inner and outer surfels interleave within
    millimetres; what the renders show in front is what the training's segmentation loss shaped."""
    from collections import namedtuple

    import drjit as dr

    from ..render import RenderOptions, render
    from .tsdf import sphere_cameras
    m = np.asarray(cloud.means.numpy(), np.float64)
    lo, hi = m.min(0), m.max(0)
    diag = float(np.linalg.norm(hi - lo))
    n_labels = int(np.asarray(cloud.layers.numpy()).max()) + 1
    LabelView = namedtuple("LabelView", "camera labels")
    shots = []
    with dr.suspend_grad():
        for cam in sphere_cameras(0.5 * (lo + hi), 0.5 * diag, views, res):
            o = render(cloud, cam, RenderOptions(K=32, num_labels=n_labels, lowpass_extent=diag / resolution / 4))
            L, a = o.numpy("labels"), o.numpy("alpha")[..., 0]
            mine = (L.argmax(-1) == layer) & (a > 0.5)
            shots.append(LabelView(cam, np.where(mine, 2, np.where(a > 0.5, 1, 0)).astype(np.uint8)))
    keep, _ = vote_garment(vertices, faces, shots, garment_label=2, min_faces=min_faces, vote_res=2 * res)
    return keep


def submesh(vertices, faces, keep: np.ndarray):
    """(vertices, faces) of the faces ``keep`` with unused vertices removed."""
    f = np.asarray(faces, np.int64)[keep]
    vid, inv = np.unique(f, return_inverse=True)
    return np.asarray(vertices)[vid], inv.reshape(-1, 3)
