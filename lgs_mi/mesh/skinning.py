"""Skinning weights of a layer mesh transferred from the body, and linear blend skinning between two poses.

**Transfer** (after Abdrashitov et al., "Robust Skin Weights Transfer via Weight Inpainting", SIGGRAPH Asia 2023):
a vertex of the layer mesh takes the weights of its closest point on the body surface (the barycentric blend of
that triangle's vertex weights) when that point lies within ``max_distance`` and the body's normal there is within
``max_angle`` of the vertex normal; every other vertex gets weights inpainted from the accepted ones, the harmonic
solution L_uu W_u = −L_uk W_k of the mesh's uniform graph Laplacian (the vertices of a connected piece with no
accepted vertex keep their closest points' weights). The normal test is what separates a sleeve from the torso
beside it: under the arm the sleeve faces the torso, whose surface faces the other way. The skinning grid of
training (``body.canonical.SkinningGrid``: a blend of the 4 nearest body vertices per voxel, trilinear) gives a
loose sleeve's underside the torso's weights too: the generator's t-shirt of ``male_tshirt_trousers``, posed from
its capture pose to ``arms_raised``, lay 10.4 mm RMS from the generator's own posing (99th percentile 63 mm, the
worst vertex 149 mm) through the grid, 2.8 mm (15 / 33 mm) with transferred weights (``benchmarks/skinning.py``;
``docs/animation.md``, "Skinning weights transferred from the body").

Only the garment takes transferred weights. The inner layer lies on the body, where the grid is the body's own
weights smoothed over a voxel (2 cm): with transferred weights there as well, the 256² run's seated pose scored
0.28 dB lower unmasked (the back of a bent knee stood out of the silhouette) and every masked score moved by
0.05 dB or less.

**Posing** a mesh from the pose with bone transforms T_from to T_to: x' = A_to(w) A_from(w)⁻¹ x with
A(w) = Σ_b w_b T_b per vertex, the relation the training's ``Poser`` uses between the canonical and the observed
pose; for T_to = T_from it is the identity up to rounding.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import vertex_normals
from .binding import face_bases, nearest_faces
from .deform import uniform_laplacian


@dataclass(frozen=True)
class WeightTransfer:
    max_angle: float = 30.0        # degrees between the vertex normal and the body's normal at its closest point
    max_distance: float = 0.05     # of the body's bounding-box diagonal (Abdrashitov et al. use 0.05)
    top: int = 8                   # bones kept per vertex


@dataclass
class SkinWeights:
    """Per vertex the ``top`` largest weights: ``bones`` (V, top) indices, ``weights`` (V, top) rows summing to 1;
    ``accepted`` (V,) whether the vertex took its closest body point's weights (else inpainted)."""
    bones: np.ndarray
    weights: np.ndarray
    accepted: np.ndarray

    def dense(self, n_bones: int) -> np.ndarray:
        W = np.zeros((len(self.bones), n_bones))
        np.put_along_axis(W, self.bones, self.weights.astype(np.float64), 1)
        return W


def transfer_weights(vertices, faces, body_vertices, body_faces, body_weights,
                     cfg: WeightTransfer = WeightTransfer()) -> SkinWeights:
    """Skinning weights of the mesh (``vertices``, ``faces``) from the body's dense (V_body, B) ``body_weights``,
    both in the same pose (module docstring)."""
    import scipy.sparse.csgraph as csgraph
    import scipy.sparse.linalg as spl
    import trimesh
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    bv, bf = np.asarray(body_vertices, np.float64), np.asarray(body_faces, np.int64)
    if len(v) == 0 or len(f) == 0:
        raise ValueError("transfer_weights: the mesh has no vertices or faces")
    if body_weights.shape[0] != len(bv):
        raise ValueError(f"transfer_weights: {body_weights.shape[0]} body weight rows for {len(bv)} body vertices")
    tri = nearest_faces(v, bv, bf)
    corners = bv[bf[tri]]
    cp = trimesh.triangles.closest_point(corners, v)
    bary = trimesh.triangles.points_to_barycentric(corners, cp)
    W = np.einsum("vk,vkb->vb", np.clip(bary, 0, 1), np.asarray(body_weights, np.float64)[bf[tri]])
    W /= np.maximum(W.sum(1, keepdims=True), 1e-12)
    nb = face_bases(bv, bf[tri])[:, :, 2]                  # the unit normals of those body triangles
    reach = cfg.max_distance * float(np.linalg.norm(np.ptp(bv, 0)))
    ok = (np.linalg.norm(cp - v, axis=1) <= reach) & \
         (np.einsum("vi,vi->v", vertex_normals(v, f), nb) >= np.cos(np.radians(cfg.max_angle)))
    L = uniform_laplacian(len(v), f)
    _, piece = csgraph.connected_components(L != 0, directed=False)
    anchored = np.isin(piece, np.unique(piece[ok]))          # pieces that hold an accepted vertex
    u, k = np.nonzero(~ok & anchored)[0], np.nonzero(ok)[0]
    if len(u):
        W[u] = spl.splu(L[u][:, u].tocsc()).solve(np.ascontiguousarray(-(L[u][:, k] @ W[k])))
    return _top(np.clip(W, 0, None), cfg.top, ok)


def _top(W: np.ndarray, top: int, accepted: np.ndarray) -> SkinWeights:
    """The ``top`` largest of dense (V, B) weights per vertex, renormalised."""
    bones = np.argsort(-W, axis=1)[:, :top]
    w = np.take_along_axis(W, bones, 1)
    w /= np.maximum(w.sum(1, keepdims=True), 1e-12)
    return SkinWeights(bones.astype(np.int32), w.astype(np.float32), accepted)


def grid_weights(grid, vertices, n_bones: int, top: int = WeightTransfer.top) -> SkinWeights:
    """The training's skinning grid (``body.canonical.SkinningGrid``) at the vertices, as per-vertex weights: posed
    by :func:`lbs` from any pose the grid posed them to, they land about where the grid puts them (exactly where a
    vertex's trilinear blend holds at most ``top`` bones)."""
    return _top(grid.lookup_numpy(vertices, n_bones), top, np.ones(len(vertices), bool))


def layer_weights(layer: str, vertices, faces, body, grid) -> SkinWeights:
    """The skinning weights of a layer's canonical mesh: the garment's (``"outer"``) transferred from the canonical
    ``body`` (a BodyInstance), the inner layer's those of the training's ``grid`` (module docstring)."""
    if layer == "outer":
        return transfer_weights(vertices, faces, body.vertices, body.faces, body.weights)
    if layer == "inner":
        return grid_weights(grid, vertices, len(body.bone_labels))
    raise ValueError(f"layer_weights: layer must be 'inner' or 'outer', got {layer!r}")


def lbs(vertices, skin: SkinWeights, T_from: np.ndarray, T_to: np.ndarray) -> np.ndarray:
    """The mesh's vertices in the pose ``T_from`` (B, 4, 4) moved to the pose ``T_to`` (module docstring)."""
    w = skin.weights.astype(np.float64)[:, :, None, None]
    A0 = (w * np.asarray(T_from, np.float64)[skin.bones]).sum(1)
    A1 = (w * np.asarray(T_to, np.float64)[skin.bones]).sum(1)
    x = np.asarray(vertices, np.float64)
    rest = np.linalg.solve(A0[:, :3, :3], (x - A0[:, :3, 3])[:, :, None])[:, :, 0]
    return np.einsum("vij,vj->vi", A1[:, :3, :3], rest) + A1[:, :3, 3]


@dataclass
class SkinnedMesh:
    """A mesh's vertices in a reference pose (its bone ``transforms``) and their skinning weights; posed to other
    bone transforms by :func:`lbs`, to its own unchanged (a copy)."""
    vertices: np.ndarray       # (V,3) in the reference pose
    skin: SkinWeights
    transforms: np.ndarray     # (B,4,4)

    def posed(self, transforms: np.ndarray) -> np.ndarray:
        if np.array_equal(transforms, self.transforms):
            return self.vertices.copy()
        return lbs(self.vertices, self.skin, self.transforms, transforms)
