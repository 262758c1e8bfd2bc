"""Garment–body penetration and its removal by a Laplacian deformation of the garment mesh (paper, "Mesh
Extraction and Virtual Try-on": LBS for both layer meshes, then a Laplacian deformation of the outer layer).

**Depth** of a point against a body mesh: its distance to the closest point c of the mesh, negative inside. Inside
is decided by ray casting (the inner layer's TSDF mesh is closed), not by the normal at c: at a concave crease
(the armpit of raised arms) the normal of the nearest face points into the other side, and a vertex pushed along
it stays inside (measured: 38–50 of 171 such vertices left inside after three rounds). The way out is towards c.

**De-penetration**: with x₀ the garment's vertices after skinning and L the uniform graph Laplacian of the
garment mesh, solve

    min_x ‖L x − L x₀‖² + w_c² Σ_{i∈C} ‖x_i − t_i‖² + w_a² Σ_{i∉C} ‖x_i − x₀_i‖²

where C holds every vertex found closer than its clearance g_i to the body (or inside it) and
t_i = x_i + (g_i − depth_i)·n_i pushes it out to it. The clearance is ``gap``, or per vertex the clearance the
garment had over its own body where it was reconstructed (``clearance``, clipped to [``gap``,
``max_clearance``]): a layer's surfels sit a
few millimetres inside its TSDF mesh (measured: garment surfel centres 4.7 mm, inner ones 7.4 mm, medians), so a
garment put 3 mm outside another body's mesh shows that body's surfels through it. The Laplacian term keeps the garment's shape (its differential coordinates), the weak
anchors keep the rest in place. C grows and the targets are refreshed for ``iterations`` rounds (a moved vertex can
pull a neighbour in). Vertices still inside after the last round are reported, then moved out along the normal
towards their closest body point, and what is still inside after that (a fold of the posed body, as at raised
shoulders, where the closest point leads into the other sheet) along the garment's own normal past the point
where that ray leaves the body (at most ``max_push``: a longer ray went through a whole limb — measured
moves of up to 0.56 m without the limit); ``project_rounds`` rounds, re-tested in between. What is still inside
then sits where the posed body overlaps itself (an LBS fold), where the closest point and the garment normal both
lead into the other sheet (measured at arms_raised: 69 vertices 0–4 mm deep whose garment-normal exits lay
10–84 cm away): each escapes along the shortest of 28 directions (the 26 of a 3×3×3 grid and ± the garment normal)
whose exit, within ``max_push``, the inside test itself confirms (``escape``); one whose exit plus its clearance lands
in another part of the body (the raised arm beside the torso) escapes with the least gap instead, and what is still
inside goes round again with the garment's normals taken anew (``escape_rounds``: on a 256² run's raised arms 3
vertices were left inside before these two steps). The counts are returned.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .binding import nearest_faces


class BodyMesh:
    """A closed, outward-wound body mesh for the queries below, with what they share built once: the face
    normals, a k-d tree of face centres and the Mitsuba scene for ray casts."""

    def __init__(self, vertices, faces):
        import trimesh
        from scipy.spatial import cKDTree
        self.v = np.asarray(vertices, np.float64)
        self.f = np.asarray(faces, np.int64)
        m = trimesh.Trimesh(self.v, self.f, process=False)
        self.face_normals, self.vertex_normals = m.face_normals, m.vertex_normals
        self.tree = cKDTree(self.v[self.f].mean(1))
        from ..dataset.mitsuba_gt import GTScene
        from ..scan.mesh import TexturedMesh
        self.scene = GTScene([TexturedMesh("m", self.v, self.f, 1, vertex_colors=np.zeros_like(self.v))]).scene

    def inside(self, points: np.ndarray) -> np.ndarray:
        """Which points lie inside: of three rays (along +Z, +X and a skew direction), at least two first meet the
        mesh from behind (their direction along its geometric normal)."""
        import drjit as dr
        import mitsuba as mi
        o = mi.Point3f(*[mi.Float(np.ascontiguousarray(points[:, i], np.float32)) for i in range(3)])
        votes = np.zeros(len(points), int)
        for d in ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.48, -0.6, 0.64)):
            si = self.scene.ray_intersect(mi.Ray3f(o, mi.Vector3f(*d)))
            back = si.is_valid() & (dr.dot(si.n, mi.Vector3f(*d)) > 0)
            dr.eval(back)
            votes += np.asarray(back, bool)
        return votes >= 2

    def exit_distance(self, points, directions, hits: int = 4) -> np.ndarray:
        """Distance along each ray (point, unit direction) to where it leaves the mesh: the first intersection met
        from behind, following up to ``hits`` intersections; 0 where the ray leaves no surface from behind."""
        import drjit as dr
        import mitsuba as mi
        f32 = lambda a, i: mi.Float(np.ascontiguousarray(a[:, i], np.float32))
        d = mi.Vector3f(*[f32(directions, i) for i in range(3)])
        t = np.zeros(len(points))
        found = np.zeros(len(points), bool)     # met a face from behind
        done = np.zeros(len(points), bool)      # found, or left every surface without
        for _ in range(hits):
            o = np.asarray(points) + (t + 1e-5)[:, None] * directions
            si = self.scene.ray_intersect(mi.Ray3f(mi.Point3f(*[f32(o, i) for i in range(3)]), d))
            back = si.is_valid() & (dr.dot(si.n, d) > 0)
            dr.eval(back, si.t)
            valid, back, ti = np.asarray(si.is_valid(), bool), np.asarray(back, bool), np.asarray(si.t, np.float64)
            new = ~done & back
            found |= new
            done |= new | ~valid
            step = ~done | new
            t[step] += ti[step] + 1e-5
            if done.all():
                break
        return np.where(found, t, 0.0)

    def union_exit(self, points, directions, hits: int = 8) -> np.ndarray:
        """Distance along each ray to where it leaves the region the mesh encloses even where the mesh overlaps
        itself: with every crossing along the ray counted (+1 leaving through a face from behind, −1 entering), the
        point lies inside that many sheets, and the ray is out where its running count of sheets left reaches that
        number; 0 where the ray is not inside or crosses more than ``hits`` faces."""
        import drjit as dr
        import mitsuba as mi
        f32 = lambda a, i: mi.Float(np.ascontiguousarray(a[:, i], np.float32))
        d = mi.Vector3f(*[f32(directions, i) for i in range(3)])
        n = len(points)
        ts, signs = np.zeros((n, hits)), np.zeros((n, hits), int)
        t = np.zeros(n)
        alive = np.ones(n, bool)
        for k in range(hits + 1):      # the last cast only asks whether a ray crosses more than ``hits`` faces
            o = np.asarray(points) + (t + 1e-5)[:, None] * directions
            si = self.scene.ray_intersect(mi.Ray3f(mi.Point3f(*[f32(o, i) for i in range(3)]), d))
            back = si.is_valid() & (dr.dot(si.n, d) > 0)
            dr.eval(back, si.t)
            valid = np.asarray(si.is_valid(), bool) & alive
            alive = valid
            if k == hits or not alive.any():
                break
            t = np.where(valid, t + np.asarray(si.t, np.float64) + 1e-5, t)
            ts[:, k] = t
            signs[:, k] = np.where(valid, np.where(np.asarray(back, bool), 1, -1), 0)
        depth = signs.sum(1)                          # sheets the point is inside (rays that left the mesh)
        left = np.cumsum(signs, 1)
        out = (left >= depth[:, None]) & (signs != 0)
        first = out.argmax(1)
        ok = ~alive & (depth > 0) & out.any(1)
        return np.where(ok, ts[np.arange(n), first], 0.0)

    def depth(self, points: np.ndarray):
        """(signed distance (N,), outward unit direction (N,3)): the distance to the closest point c of the mesh,
        negative inside; the direction from the point towards c for a point inside, away from c for one outside
        (the face normal where the two are too close to tell)."""
        import trimesh
        fid = nearest_faces(points, self.v, self.f, tree=self.tree)
        cp = trimesh.triangles.closest_point(self.v[self.f[fid]], points)
        d = points - cp
        dist = np.linalg.norm(d, axis=1)
        sign = np.where(self.inside(points), -1.0, 1.0)
        u = np.where(dist[:, None] > 1e-7, sign[:, None] * d / np.maximum(dist, 1e-12)[:, None],
                     self.face_normals[fid])
        return sign * dist, u

    def self_overlap(self) -> int:
        """Vertices still inside the mesh when moved 2 mm outwards: where the mesh overlaps itself."""
        return int(self.inside(self.v + 0.002 * self.vertex_normals).sum())


def inside_mesh(points, vertices, faces) -> np.ndarray:
    return BodyMesh(vertices, faces).inside(points)


def body_depth(points, vertices, faces):
    return BodyMesh(vertices, faces).depth(points)


def garment_clearance(garment_v, inner_mesh: tuple, body_mesh: tuple) -> np.ndarray:
    """(V,) each garment vertex's clearance over its own inner layer (``depenetrate`` keeps it in every pose and on
    every body): its signed depth over the inner mesh, but never more than over the body model (``body_mesh``,
    the canonical body): an inner layer that lost its legs under a skin-tight suit left the suit's legs
    centimetres from the inner mesh, and that clearance pushed the suit out on every other body."""
    return np.minimum(body_depth(garment_v, *inner_mesh)[0], body_depth(garment_v, *body_mesh)[0])


def uniform_laplacian(n_vertices: int, faces: np.ndarray):
    """Sparse (V,V) L = I − D⁻¹A over the mesh's edges (isolated vertices: a zero row)."""
    import scipy.sparse as sp
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, 1), axis=0)
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                      shape=(n_vertices, n_vertices)).tocsr()
    deg = np.asarray(A.sum(1)).ravel()
    inv = np.where(deg > 0, 1.0 / np.maximum(deg, 1), 0.0)
    return (sp.diags((deg > 0).astype(float)) - sp.diags(inv) @ A).tocsr()


def _escape_directions() -> np.ndarray:
    g = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if a or b or c], float)
    return g / np.linalg.norm(g, axis=1, keepdims=True)


def escape(body: BodyMesh, points: np.ndarray, normals: np.ndarray, gap: np.ndarray, max_push: float):
    """(new points, escaped mask): each point moved ``gap`` past the exit of the shortest ray out of the body among
    the 26 grid directions and ± its normal, taking only exits within ``max_push`` that ``body.inside`` confirms;
    points with none stay where they are."""
    dirs = _escape_directions()
    n, m = len(points), len(dirs) + 2
    D = np.concatenate([np.broadcast_to(dirs, (n, len(dirs), 3)), normals[:, None], -normals[:, None]], 1)
    T = np.stack([body.union_exit(points, np.ascontiguousarray(D[:, j])) for j in range(m)], 1)
    P = points[:, None, :] + (T + gap[:, None])[..., None] * D
    ok = (T > 0) & (T <= max_push) & ~body.inside(P.reshape(-1, 3)).reshape(n, m)
    T = np.where(ok, T, np.inf)
    j = T.argmin(1)
    escaped = np.isfinite(T[np.arange(n), j])
    out = points.copy()
    out[escaped] = P[np.nonzero(escaped)[0], j[escaped]]
    return out, escaped


@dataclass
class DepenetrationConfig:
    gap: float = 0.003          # m: garment vertices end at least this far outside the body
    max_clearance: float = 0.03  # m: the most clearance a vertex keeps from its own body (``clearance``)
    iterations: int = 4         # rounds of solve → re-test
    constraint_weight: float = 1.0
    anchor_weight: float = 0.05
    project_rounds: int = 3     # then move what is left inside out (module docstring; re-tested each round)
    max_push: float = 0.02      # m: the longest move along the garment's normal (longer rays cross a whole limb)
    escape_rounds: int = 3      # rounds of ``escape`` for what is still inside (module docstring)


def depenetrate(garment_v: np.ndarray, garment_f: np.ndarray, body_v: np.ndarray, body_f: np.ndarray,
                cfg: DepenetrationConfig = DepenetrationConfig(), clearance: np.ndarray | None = None):
    """(new garment vertices, counts) with counts = {'inside_before', 'inside_after_laplacian', 'escaped',
    'inside_after', 'constrained', 'max_depth_before_m', 'mean_displacement_m', 'body_self_overlap_vertices'}."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import factorized
    x0 = np.asarray(garment_v, np.float64)
    body = BodyMesh(body_v, body_f)
    depth, nrm = body.depth(x0)
    counts = {"inside_before": int((depth < 0).sum()), "max_depth_before_m": float(max(0.0, -depth.min()))}
    L = uniform_laplacian(len(x0), garment_f)
    LtL = (L.T @ L).tocsr()
    rhs_lap = LtL @ x0
    g = np.full(len(x0), cfg.gap) if clearance is None else np.clip(clearance, cfg.gap, cfg.max_clearance)
    C = depth < g
    target = x0.copy()
    x = x0.copy()
    for _ in range(cfg.iterations if C.any() else 0):
        target[C] = x[C] + np.maximum(g[C] - depth[C], 0.0)[:, None] * nrm[C]
        w = np.where(C, cfg.constraint_weight, cfg.anchor_weight) ** 2
        anchor = np.where(C[:, None], target, x0)
        solve = factorized((LtL + sp.diags(w)).tocsc())
        b = rhs_lap + w[:, None] * anchor
        x = np.stack([solve(b[:, j]) for j in range(3)], 1)
        depth, nrm = body.depth(x)
        C |= depth < g
    counts["inside_after_laplacian"] = int((depth < 0).sum())
    counts["constrained"] = int(C.sum())
    import trimesh
    for r in range(cfg.project_rounds):
        inside = depth < 0
        if not inside.any():
            break
        if r == 0:
            x[inside] += (g[inside] - depth[inside])[:, None] * nrm[inside]
        else:   # still inside: out along the garment's own normal, past where that ray leaves the body
            gn = trimesh.Trimesh(x, garment_f, process=False).vertex_normals[inside]
            t = body.exit_distance(x[inside], gn)
            t = np.where((t > 0) & (t <= cfg.max_push), t + g[inside], 0.0)  # not through a whole limb
            x[inside] += t[:, None] * gn
        depth, nrm = body.depth(x)
    counts["escaped"] = 0
    for _ in range(cfg.escape_rounds):   # the garment's normals are taken anew each round
        inside = depth < 0
        if not inside.any():
            break
        gn = trimesh.Trimesh(x, garment_f, process=False).vertex_normals[inside]
        out, escaped = escape(body, x[inside], gn, g[inside], cfg.max_push)
        if not escaped.all():   # the exit plus a vertex's clearance lands in another part: the least gap then
            out[~escaped], escaped[~escaped] = escape(body, x[inside][~escaped], gn[~escaped],
                                                      np.full(int((~escaped).sum()), cfg.gap), cfg.max_push)
        x[inside] = out
        counts["escaped"] += int(escaped.sum())
        depth, nrm = body.depth(x)
    counts["inside_after"] = int((depth < 0).sum())
    # where a posed body overlaps itself (LBS folds at raised shoulders, at the hip when seated) "inside" has no
    # way out nearby; body vertices still inside the body when moved 2 mm outwards say how much of that there is
    counts["body_self_overlap_vertices"] = body.self_overlap()
    counts["mean_displacement_m"] = float(np.linalg.norm(x - x0, axis=1).mean())
    return x, counts
