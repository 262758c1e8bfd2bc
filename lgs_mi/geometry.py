"""Small numpy geometry helpers (rotations, frames) shared by scene builders."""
from __future__ import annotations

import numpy as np


def azimuth_deg(offset: np.ndarray) -> np.ndarray:
    """Degrees around the subject of (…,3) offsets from its centre: 0 = in front (−Y, where the rig's azimuth 0
    stands), counter-clockwise seen from above (+Z)."""
    d = np.asarray(offset, np.float64)
    return np.degrees(np.arctan2(d[..., 0], -d[..., 1]))


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """(…,3,3) rotation matrices → (…,4) unit quaternions w x y z (Shepperd's method, w ≥ 0)."""
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    q = np.empty((len(flat), 4))
    for idx, m in enumerate(flat):
        t = np.trace(m)
        if t > 0:
            s = 0.5 / np.sqrt(t + 1)
            q[idx] = [0.25 / s, (m[2, 1] - m[1, 2]) * s, (m[0, 2] - m[2, 0]) * s, (m[1, 0] - m[0, 1]) * s]
        else:
            i = int(np.argmax(np.diag(m)))
            j, k = (i + 1) % 3, (i + 2) % 3
            s = 2 * np.sqrt(1 + m[i, i] - m[j, j] - m[k, k])
            v = np.zeros(4)
            v[0] = (m[k, j] - m[j, k]) / s
            v[1 + i] = 0.25 * s
            v[1 + j] = (m[j, i] + m[i, j]) / s
            v[1 + k] = (m[k, i] + m[i, k]) / s
            q[idx] = v
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def quat_matrix(q: np.ndarray) -> np.ndarray:
    """(N,4) quaternions w x y z (normalised here) → (N,3,3) rotation matrices, columns t_u, t_v, n."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], 1),
                     np.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], 1),
                     np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], 1)], 2)


def frames_from_normals(normals: np.ndarray, rng=None) -> np.ndarray:
    """(N,3) normals → (N,3,3) rotations whose third column is the normal, with a random spin if ``rng``."""
    nrm = np.asarray(normals, dtype=np.float64)
    nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    a = np.where(np.abs(nrm[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    tu = np.cross(a, nrm)
    tu /= np.linalg.norm(tu, axis=1, keepdims=True)
    tv = np.cross(nrm, tu)
    if rng is not None:
        phi = rng.uniform(0, 2 * np.pi, (len(nrm), 1))
        tu, tv = np.cos(phi) * tu + np.sin(phi) * tv, -np.sin(phi) * tu + np.cos(phi) * tv
    return np.stack([tu, tv, nrm], 2)


def quats_from_normals(normals: np.ndarray, rng=None) -> np.ndarray:
    return rotmat_to_quat(frames_from_normals(normals, rng))


def nearest_point_to_lines(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Least-squares point closest to every line o + t·d (d unit): where a ring of cameras looks."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for o, d in zip(np.asarray(origins, np.float64), np.asarray(directions, np.float64)):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    return np.linalg.lstsq(A, b, rcond=None)[0]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, unit: bool = True) -> np.ndarray:
    """Area-weighted vertex normals of a triangle mesh: the sums of the faces' cross products at each vertex,
    scaled to unit length (``unit``; a vertex without face area keeps a zero normal)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12) if unit else n
