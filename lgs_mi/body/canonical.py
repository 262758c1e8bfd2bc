"""Canonical space: the body in lgs-mi's canonical pose, a grid of skinning weights around it, and posing of
surfels from canonical into an observed pose (DESIGN §6, recipe §1.4).

**Canonical pose**: the named pose ``canonical`` (``lgs_mi.body.poses``): Anny's reference stance with the legs
12° apart and the arms 35° below horizontal, so limbs are clear of the torso and of each other.

**Skinning-weight grid**: over the canonical body's bounding box padded by ``pad`` metres, ``resolution`` voxels
along the longest axis (cubic voxels). Each grid point takes the inverse-distance-weighted (power 2) skinning
weights of its ``k`` = 4 nearest canonical body vertices: on the surface this is the vertex's own weights, off
the surface it varies smoothly, and between the legs or under the arms it blends the two sides instead of
jumping from one to the other at the midline. Far from the body the nearest vertices still decide, so loose
garments follow the closest limb. Each voxel keeps its ``top`` (= 8) largest bone weights, renormalised. Lookup is
trilinear (points outside the box clamp to it), so a surfel's weights are a continuous function of its centre.

**Posing**: a point with weights w maps with A_obs(w) · A_can(w)⁻¹, where A_x(w) = Σ_b w_b T_b^x and T_b^x are
Anny's rest → pose bone transforms: exact for mesh vertices skinned with the same weights. A surfel's tangents are
mapped by the linear part M of that matrix and re-orthonormalised (Gram-Schmidt, t_u first), so it stays tangent
to the deformed surface with a proper rotation; scales are unchanged. Everything is Dr.Jit and differentiable
with respect to the surfel parameters.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import backend


@dataclass
class SkinningGrid:
    origin: np.ndarray    # (3,) world position of voxel (0,0,0) centre
    spacing: float        # voxel size, metres
    shape: tuple          # (nx, ny, nz)
    bones: np.ndarray     # (nx*ny*nz, top) int bone ids, x fastest
    weights: np.ndarray   # (nx*ny*nz, top) float weights, rows sum to 1

    @classmethod
    def build(cls, vertices: np.ndarray, skin_weights: np.ndarray, resolution: int = 96, pad: float = 0.1,
              k: int = 4, top: int = 8) -> "SkinningGrid":
        from scipy.spatial import cKDTree
        if resolution < 8:
            raise ValueError(f"SkinningGrid.resolution: need at least 8, got {resolution}")
        lo, hi = vertices.min(0) - pad, vertices.max(0) + pad
        spacing = float((hi - lo).max() / (resolution - 1))
        shape = tuple(int(np.ceil((hi[i] - lo[i]) / spacing)) + 1 for i in range(3))
        gx, gy, gz = (lo[i] + spacing * np.arange(shape[i]) for i in range(3))
        pts = np.stack(np.meshgrid(gx, gy, gz, indexing="ij"), -1).transpose(2, 1, 0, 3).reshape(-1, 3)  # x fastest
        d, idx = cKDTree(vertices).query(pts, k=k)
        iw = 1.0 / np.maximum(d, 1e-6) ** 2
        iw /= iw.sum(1, keepdims=True)
        W = np.zeros((len(pts), skin_weights.shape[1]), np.float32)
        for j in range(k):
            W += iw[:, j:j + 1].astype(np.float32) * skin_weights[idx[:, j]].astype(np.float32)
        bones = np.argsort(-W, axis=1)[:, :top]
        w = np.take_along_axis(W, bones, 1)
        w /= np.maximum(w.sum(1, keepdims=True), 1e-12)
        return cls(lo.astype(np.float64), spacing, shape, bones.astype(np.int32), w.astype(np.float32))

    def lookup_numpy(self, points: np.ndarray, n_bones: int) -> np.ndarray:
        """Dense (N, B) trilinear weights at points (reference implementation, used by checks)."""
        g = (np.asarray(points) - self.origin) / self.spacing
        nx, ny, nz = self.shape
        g = np.clip(g, 0, np.array([nx, ny, nz]) - 1 - 1e-6)
        i0 = np.floor(g).astype(int)
        f = g - i0
        out = np.zeros((len(points), n_bones))
        for c in range(8):
            o = np.array([(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1])
            wc = np.prod(np.where(o, f, 1 - f), 1)
            vid = (i0[:, 0] + o[0]) + nx * ((i0[:, 1] + o[1]) + ny * (i0[:, 2] + o[2]))
            for t in range(self.bones.shape[1]):
                np.add.at(out, (np.arange(len(points)), self.bones[vid, t]), wc * self.weights[vid, t])
        return out


class Poser:
    """Maps canonical points and surfels to an observed pose through a SkinningGrid."""

    def __init__(self, grid: SkinningGrid, T_can: np.ndarray, T_obs: np.ndarray):
        backend.init()
        import mitsuba as mi
        if T_can.shape != T_obs.shape or T_can.shape[1:] != (4, 4):
            raise ValueError("Poser: bone transforms must both be (B, 4, 4)")
        self.grid = grid
        self.n_bones = len(T_can)
        # A_x(w) = Σ_b w_b T_b^x is linear in w and the lookup is trilinear in the voxels' weights, so the blend
        # of a point is the trilinear blend of per-voxel matrices: 8 corners × 24 entries gathered per point
        # instead of 8 corners × 8 bones × (2 + 24) (8k surfels: forward kernel 17 → 1.0 ms, backward 22 → 1.4 ms)
        rows = lambda T: np.einsum("vt,vtij->vij", grid.weights.astype(np.float64),
                                   np.asarray(T, np.float64)[grid.bones][:, :, :3, :]).reshape(-1, 12)
        self._A = mi.Float(np.ascontiguousarray(np.concatenate([rows(T_can), rows(T_obs)], 1), np.float32).ravel())
        self.T_can, self.T_obs = T_can, T_obs

    def _blend(self, x):
        """Blended (A_can, A_obs) 4×4 matrices (as 12-entry lists, row-major 3×4) at points x (Point3f)."""
        import drjit as dr
        import mitsuba as mi
        g = self.grid
        nx, ny, nz = g.shape
        u = (mi.Vector3f(dr.detach(x)) - mi.Vector3f(*[float(v) for v in g.origin])) / g.spacing
        u = mi.Vector3f(dr.clip(u.x, 0, nx - 1 - 1e-4), dr.clip(u.y, 0, ny - 1 - 1e-4), dr.clip(u.z, 0, nz - 1 - 1e-4))
        # trilinear weights depend on x differentiably (through the fractional part)
        ud = (mi.Vector3f(x) - mi.Vector3f(*[float(v) for v in g.origin])) / g.spacing
        i0 = mi.Vector3u(mi.UInt32(dr.floor(u.x)), mi.UInt32(dr.floor(u.y)), mi.UInt32(dr.floor(u.z)))
        f = ud - mi.Vector3f(i0)
        A = [mi.Float(0.0) for _ in range(24)]
        for c in range(8):
            o = ((c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1)
            wc = (f.x if o[0] else 1 - f.x) * (f.y if o[1] else 1 - f.y) * (f.z if o[2] else 1 - f.z)
            vid = (i0.x + o[0]) + nx * ((i0.y + o[1]) + ny * (i0.z + o[2]))
            for e in range(24):
                A[e] += wc * dr.gather(mi.Float, self._A, vid * 24 + e)
        return A[:12], A[12:]

    @staticmethod
    def _apply(A, v, w1: float):
        import mitsuba as mi
        return mi.Vector3f(A[0] * v.x + A[1] * v.y + A[2] * v.z + w1 * A[3],
                           A[4] * v.x + A[5] * v.y + A[6] * v.z + w1 * A[7],
                           A[8] * v.x + A[9] * v.y + A[10] * v.z + w1 * A[11])

    @staticmethod
    def _inverse_affine(A):
        """Inverse of a 3×4 affine (list of 12) as a list of 12."""
        import drjit as dr
        import mitsuba as mi
        m = mi.Matrix3f(A[0], A[1], A[2], A[4], A[5], A[6], A[8], A[9], A[10])
        mi_ = dr.rcp(m)
        t = mi.Vector3f(A[3], A[7], A[11])
        ti = -(mi_ @ t)
        return [mi_[0, 0], mi_[0, 1], mi_[0, 2], ti.x, mi_[1, 0], mi_[1, 1], mi_[1, 2], ti.y,
                mi_[2, 0], mi_[2, 1], mi_[2, 2], ti.z]

    def pose_points(self, x):
        """Canonical points (Point3f) → observed points, differentiable."""
        import mitsuba as mi
        Acan, Aobs = self._blend(x)
        rest = self._apply(self._inverse_affine(Acan), mi.Vector3f(x), 1.0)
        return mi.Point3f(self._apply(Aobs, rest, 1.0)), (Acan, Aobs)

    def pose_numpy(self, v: np.ndarray) -> np.ndarray:
        """Canonical points (V,3) → observed points (V,3), numpy in and out."""
        import mitsuba as mi
        y, _ = self.pose_points(mi.Point3f(*[mi.Float(np.asarray(v)[:, i].astype(np.float32)) for i in range(3)]))
        return np.stack([np.asarray(c, np.float64) for c in (y.x, y.y, y.z)], 1)

    def pose_cloud(self, cloud):
        """A SurfelCloud in canonical space → the same surfels in the observed pose (new tensors, differentiable)."""
        import drjit as dr
        import mitsuba as mi

        from ..render.surfel_math import quat_to_frame
        from ..surfels import SurfelCloud
        x = dr.unravel(mi.Point3f, cloud.means.array)
        y, (Acan, Aobs) = self.pose_points(x)
        Ainv = self._inverse_affine(Acan)
        tu, tv, _ = quat_to_frame(dr.unravel(mi.Vector4f, cloud.quats.array))
        M = lambda v: self._apply(Aobs, self._apply(Ainv, v, 0.0), 0.0)
        a, b = M(tu), M(tv)
        tu2 = dr.normalize(a)
        tv2 = dr.normalize(b - dr.dot(b, tu2) * tu2)
        n2 = dr.cross(tu2, tv2)
        q = frame_to_quat(tu2, tv2, n2)
        n = len(cloud)
        return SurfelCloud(mi.TensorXf(dr.ravel(y), shape=(n, 3)), mi.TensorXf(dr.ravel(q), shape=(n, 4)),
                           cloud.log_scales, cloud.opacity_logits, cloud.sh, cloud.layers)


def frame_to_quat(tu, tv, n):
    """Rotation with columns (t_u, t_v, n) → unit quaternion (w, x, y, z) as a Vector4f (Shepperd, branch-free)."""
    import drjit as dr
    import mitsuba as mi
    r00, r10, r20 = tu.x, tu.y, tu.z
    r01, r11, r21 = tv.x, tv.y, tv.z
    r02, r12, r22 = n.x, n.y, n.z
    tr = r00 + r11 + r22
    c0 = tr > 0
    c1 = ~c0 & (r00 >= r11) & (r00 >= r22)
    c2 = ~c0 & ~c1 & (r11 >= r22)
    s0 = dr.sqrt(dr.maximum(tr + 1, 1e-12)) * 2
    s1 = dr.sqrt(dr.maximum(1 + r00 - r11 - r22, 1e-12)) * 2
    s2 = dr.sqrt(dr.maximum(1 + r11 - r00 - r22, 1e-12)) * 2
    s3 = dr.sqrt(dr.maximum(1 + r22 - r00 - r11, 1e-12)) * 2
    q0 = mi.Vector4f(0.25 * s0, (r21 - r12) / s0, (r02 - r20) / s0, (r10 - r01) / s0)
    q1 = mi.Vector4f((r21 - r12) / s1, 0.25 * s1, (r01 + r10) / s1, (r02 + r20) / s1)
    q2 = mi.Vector4f((r02 - r20) / s2, (r01 + r10) / s2, 0.25 * s2, (r12 + r21) / s2)
    q3 = mi.Vector4f((r10 - r01) / s3, (r02 + r20) / s3, (r12 + r21) / s3, 0.25 * s3)
    return dr.select(c0, q0, dr.select(c1, q1, dr.select(c2, q2, q3)))


_SETUPS: list = []      # (body model, key, setup) of the last few canonical_setup calls of this process
_SETUPS_KEPT = 4


def canonical_setup(bm, phenotype: dict, observed_pose, resolution: int = 96):
    """(canonical BodyInstance, observed BodyInstance, SkinningGrid, Poser) for a phenotype and observed pose.

    Every stage of a decomposition builds its subject context anew, and the grid takes ~3 s (the Anny body at 96
    voxels: 0.24 M voxels), so the last few setups of the process are kept and handed out again for the same
    body model, phenotype, pose and resolution (their arrays read-only: a caller that wrote into one would change
    it for every later stage)."""
    import pickle
    key = pickle.dumps((phenotype, observed_pose, resolution))
    for model, k, setup in _SETUPS:
        if model is bm and k == key:
            return setup
    can = bm.instance(phenotype, "canonical")
    obs = bm.instance(phenotype, observed_pose)
    grid = SkinningGrid.build(can.vertices, can.weights, resolution=resolution)
    for a in (can.vertices, can.rest_vertices, can.bone_transforms, can.keypoints, obs.vertices, obs.rest_vertices,
              obs.bone_transforms, obs.keypoints, grid.origin, grid.bones, grid.weights):
        a.flags.writeable = False
    setup = (can, obs, grid, Poser(grid, can.bone_transforms, obs.bone_transforms))
    _SETUPS.append((bm, key, setup))
    del _SETUPS[:-_SETUPS_KEPT]
    return setup
