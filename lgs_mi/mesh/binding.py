"""Surfels bound to a triangle mesh, so that any deformation of the mesh carries them (the paper's "attach 2D
Gaussians to their nearest triangles"; not in the official code, recipe §1.11).

Each surfel is attached to its nearest triangle (a, b, c) with basis B = [b − a, c − a, n̂] (two edges and the
unit normal) and orthonormal frame F = (ê₁, n̂ × ê₁, n̂). It is stored as coordinates c = B⁻¹(p − a) of its centre
(barycentric position and the offset along the normal) and of its tangents, α = B⁻¹t. On a deformed mesh
(primes):

- centre p' = p + (a' − a) + (B' − B)·c, i.e. a' + B'c;
- rotation q' = quat(Q) ⊗ q with Q = I + (F' − F)Fᵀ, the triangle's rotation F'Fᵀ;
- scales s_u' = s_u·|D t_u| / |t_u| and s_v' = s_v·|(D t_v)⊥| / |t_v⊥| with D t = t + (B' − B)α the triangle's
  deformation gradient applied to the tangent (⊥: orthogonal to the first tangent): a surfel stretches with its
  triangle and keeps its offset from it; ``max_log_scales`` bounds that growth (``pipeline.animate``: at most
  ``LayerSet.max_stretch`` over the capture pose).

Written as differences from the rest mesh, the identity deformation returns every surfel bit for bit (the
differences are exact zeros; in absolute form, p = a + Bc and q = quat(F'·Fᵀ R) carry float32 rounding of ~1e-6,
which moved one pixel of a test render by 0.024 through a surfel seen edge-on). A rigid motion of the mesh is
the same rigid motion of every surfel. Everything after binding is Dr.Jit and differentiable with respect to the
deformed vertex positions.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import backend


def face_bases(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,3,3) bases per face, columns (b − a, c − a, unit normal)."""
    v = np.asarray(vertices, np.float64)
    a, b, c = (v[faces[:, i]] for i in range(3))
    e1, e2 = b - a, c - a
    n = np.cross(e1, e2)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    return np.stack([e1, e2, n], 2)


def nearest_faces(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, candidates: int = 16,
                  tree=None) -> np.ndarray:
    """Index of the nearest triangle of each point: the exact point–triangle distance (trimesh) over the
    ``candidates`` triangles whose centroids lie nearest (``tree``: a prebuilt k-d tree of the centroids)."""
    import trimesh
    from scipy.spatial import cKDTree
    v = np.asarray(vertices, np.float64)
    tri = v[faces]
    k = min(candidates, len(faces))
    _, cand = (tree if tree is not None else cKDTree(tri.mean(1))).query(points, k=k)
    cand = cand.reshape(len(points), k)
    cp = trimesh.triangles.closest_point(tri[cand.ravel()], np.repeat(points, k, axis=0))
    d = np.linalg.norm(cp - np.repeat(points, k, axis=0), axis=1).reshape(len(points), k)
    return cand[np.arange(len(points)), np.argmin(d, 1)]


@dataclass
class Binding:
    """Surfels of ``cloud`` (as given at binding) attached to ``faces`` of the mesh with ``vertices``."""
    vertices: np.ndarray   # (V,3) the rest mesh
    faces: np.ndarray      # (F,3)
    face: np.ndarray       # (N,) triangle of each surfel
    coords: np.ndarray     # (N,3,3) columns c, α_u, α_v in the triangle's basis B
    cloud: object          # the SurfelCloud as bound

    @classmethod
    def bind(cls, cloud, vertices: np.ndarray, faces: np.ndarray, face: np.ndarray | None = None) -> "Binding":
        """Each surfel bound to its nearest usable triangle (``face``: to these triangles instead, one per surfel)."""
        from ..geometry import quat_matrix
        faces = np.asarray(faces, np.int64)
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise ValueError(f"Binding.bind: faces must be a non-empty (F, 3) array, got {faces.shape}")
        v = np.asarray(vertices, np.float32).astype(np.float64)   # the rest mesh as deform() will see it
        p = np.asarray(cloud.means.numpy(), np.float64)
        R = quat_matrix(np.asarray(cloud.quats.numpy(), np.float64))
        bases = face_bases(v, faces)
        usable = np.nonzero(np.abs(np.linalg.det(bases)) > 1e-14)[0]   # marching cubes leaves zero-area triangles
        if len(usable) == 0:
            raise ValueError("Binding.bind: every triangle of the mesh has zero area")
        if face is None:
            face = usable[nearest_faces(p, v, faces[usable])]
        elif np.shape(face) != (len(p),):
            raise ValueError(f"Binding.bind: face must give one triangle per surfel ({len(p)}), got {np.shape(face)}")
        B = bases[face]
        rhs = np.stack([p - v[faces[face, 0]], R[:, :, 0], R[:, :, 1]], 2)
        return cls(v, faces, face, np.linalg.solve(B, rhs), cloud)

    def deform(self, vertices, max_log_scales: np.ndarray | None = None):
        """The bound surfels on the mesh with ``vertices`` ((V,3) array, or a flat ``mi.Float`` of V·3 values to
        differentiate through) as a new SurfelCloud; ``max_log_scales`` (N,2): the most each surfel's log scales
        may grow to (a stretched surfel is clipped there, a shrunk one keeps its scales)."""
        backend.init()
        import drjit as dr
        import mitsuba as mi

        from ..body.canonical import frame_to_quat
        from ..render.surfel_math import quat_to_frame
        from ..surfels import SurfelCloud
        if not isinstance(vertices, mi.Float):
            vertices = mi.Float(np.ascontiguousarray(np.asarray(vertices, np.float32).ravel()))
        if dr.width(vertices) != 3 * len(self.vertices):
            raise ValueError(f"Binding.deform: expected {len(self.vertices)} vertices, got {dr.width(vertices) / 3:g}")
        rest = mi.Float(np.ascontiguousarray(self.vertices.astype(np.float32).ravel()))
        ids = [mi.UInt32(self.faces[self.face, i].astype(np.uint32)) for i in range(3)]

        def basis(x):
            a, b, c = (dr.gather(mi.Vector3f, x, i) for i in ids)
            e1, e2 = b - a, c - a
            n = dr.normalize(dr.cross(e1, e2))
            u = dr.normalize(e1)
            return a, e1, e2, n, (u, dr.cross(n, u), n)

        a0, e10, e20, n0, F0 = basis(rest)
        a1, e11, e21, n1, F1 = basis(vertices)
        d1, d2, dn = e11 - e10, e21 - e20, n1 - n0
        col = lambda j: mi.Vector3f(*[mi.Float(np.ascontiguousarray(self.coords[:, i, j], np.float32))
                                      for i in range(3)])
        dB = lambda k: k.x * d1 + k.y * d2 + k.z * dn             # (B' − B)·k
        p = dr.unravel(mi.Vector3f, self.cloud.means.array) + (a1 - a0) + dB(col(0))
        # rotation of the triangle: Q = I + (F' − F) Fᵀ, exactly I for the rest mesh
        dF = [F1[i] - F0[i] for i in range(3)]
        Q = lambda v: v + dF[0] * dr.dot(F0[0], v) + dF[1] * dr.dot(F0[1], v) + dF[2] * dr.dot(F0[2], v)
        qx, qy, qz = Q(mi.Vector3f(1, 0, 0)), Q(mi.Vector3f(0, 1, 0)), Q(mi.Vector3f(0, 0, 1))
        q = quat_mul(frame_to_quat(qx, qy, qz), dr.unravel(mi.Vector4f, self.cloud.quats.array))
        # stretch along the tangents: D t = t + (B' − B) α
        tu, tv, _ = quat_to_frame(dr.unravel(mi.Vector4f, self.cloud.quats.array))
        du, dv = tu + dB(col(1)), tv + dB(col(2))
        perp = lambda b, a: b - dr.dot(b, dr.normalize(a)) * dr.normalize(a)
        ls = dr.unravel(mi.Vector2f, self.cloud.log_scales.array)
        ls = mi.Vector2f(ls.x + dr.log(dr.norm(du)) - dr.log(dr.norm(tu)),
                         ls.y + dr.log(dr.norm(perp(dv, du))) - dr.log(dr.norm(perp(tv, tu))))
        m = len(self.face)
        if max_log_scales is not None:
            top = np.asarray(max_log_scales, np.float32)
            if top.shape != (m, 2):
                raise ValueError(f"Binding.deform: max_log_scales must be ({m}, 2), got {top.shape}")
            top = dr.unravel(mi.Vector2f, mi.Float(np.ascontiguousarray(top.ravel())))
            ls = mi.Vector2f(dr.minimum(ls.x, top.x), dr.minimum(ls.y, top.y))
        return SurfelCloud(mi.TensorXf(dr.ravel(p), shape=(m, 3)), mi.TensorXf(dr.ravel(q), shape=(m, 4)),
                           mi.TensorXf(dr.ravel(ls), shape=(m, 2)), self.cloud.opacity_logits, self.cloud.sh,
                           self.cloud.layers)

    def offsets(self) -> np.ndarray:
        """Each surfel's signed offset from its triangle's plane along the normal (m)."""
        return self.coords[:, 2, 0].copy()


def quat_mul(a, b):
    """Hamilton product a ⊗ b of (w, x, y, z) quaternions (Vector4f): the rotation b, then a."""
    import mitsuba as mi
    return mi.Vector4f(a.x * b.x - a.y * b.y - a.z * b.z - a.w * b.w,
                       a.x * b.y + a.y * b.x + a.z * b.w - a.w * b.z,
                       a.x * b.z - a.y * b.w + a.z * b.x + a.w * b.y,
                       a.x * b.w + a.y * b.z - a.z * b.y + a.w * b.x)
