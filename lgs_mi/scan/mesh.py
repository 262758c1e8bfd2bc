"""Textured triangle meshes with per-face labels: the unit of a layered scan."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np


@dataclass
class TexturedMesh:
    """vertices (V,3) metres, faces (F,3); colour either ``vertex_colors`` (V,3) linear RGB in [0,1] or a texture
    (``uv`` (U,2) in [0,1], ``face_uv`` (F,3) corner indices into ``uv``, ``texture`` (H,W,3) linear RGB, row 0 at
    the top, v = 1 at the top); ``face_labels`` (F,) integer layer labels; ``weights`` (V,B) skinning weights."""
    name: str
    vertices: np.ndarray
    faces: np.ndarray
    face_labels: np.ndarray
    vertex_colors: Optional[np.ndarray] = None
    uv: Optional[np.ndarray] = None
    face_uv: Optional[np.ndarray] = None
    texture: Optional[np.ndarray] = None
    weights: Optional[np.ndarray] = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.vertices = np.asarray(self.vertices, dtype=np.float64)
        self.faces = np.asarray(self.faces, dtype=np.int64)
        self.face_labels = np.broadcast_to(np.asarray(self.face_labels, dtype=np.int64), (len(self.faces),)).copy()
        self.validate()

    def validate(self) -> None:
        n = self.name or "mesh"
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3 or len(self.vertices) == 0:
            raise ValueError(f"{n}: vertices must have shape (V>0, 3), got {self.vertices.shape}")
        if not np.all(np.isfinite(self.vertices)):
            raise ValueError(f"{n}: vertices contain NaN/inf")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise ValueError(f"{n}: faces must have shape (F>0, 3), got {self.faces.shape}")
        if self.faces.min() < 0 or self.faces.max() >= len(self.vertices):
            raise ValueError(f"{n}: face indices out of range [0, {len(self.vertices)})")
        if self.vertex_colors is None and self.texture is None:
            raise ValueError(f"{n}: needs vertex_colors or a texture")
        if self.vertex_colors is not None and np.shape(self.vertex_colors) != (len(self.vertices), 3):
            raise ValueError(f"{n}: vertex_colors must have shape ({len(self.vertices)}, 3)")
        if self.texture is not None:
            if self.uv is None or self.face_uv is None:
                raise ValueError(f"{n}: a texture needs uv and face_uv")
            if np.shape(self.face_uv) != self.faces.shape:
                raise ValueError(f"{n}: face_uv must have the shape of faces {self.faces.shape}")
            t = np.asarray(self.texture)
            if t.ndim != 3 or t.shape[2] != 3:
                raise ValueError(f"{n}: texture must be (H, W, 3), got {t.shape}")
        if self.weights is not None and len(self.weights) != len(self.vertices):
            raise ValueError(f"{n}: weights must have one row per vertex")

    def corner_split(self):
        """Vertices split at UV seams: (positions (V',3), uv (V',2) or None, faces (F,3), source vertex (V',))."""
        if self.texture is None:
            return self.vertices, None, self.faces, np.arange(len(self.vertices))
        pairs = np.stack([self.faces.ravel(), np.asarray(self.face_uv).ravel()], 1)
        uniq, inv = np.unique(pairs, axis=0, return_inverse=True)
        return self.vertices[uniq[:, 0]], np.asarray(self.uv)[uniq[:, 1]], inv.reshape(-1, 3), uniq[:, 0]

    def vertex_normals(self) -> np.ndarray:
        from ..geometry import vertex_normals
        return vertex_normals(self.vertices, self.faces)

    def with_vertices(self, vertices) -> "TexturedMesh":
        return TexturedMesh(self.name, vertices, self.faces, self.face_labels, self.vertex_colors, self.uv,
                            self.face_uv, self.texture, self.weights, dict(self.meta))

    def export(self, path) -> None:
        """PLY (vertex colours or sampled texture colours, per-face label) or OBJ (+ MTL and PNG texture)."""
        import trimesh
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix.lower() == ".obj" and self.texture is not None:
            from PIL import Image
            pos, uv, faces, _ = self.corner_split()
            tex = Image.fromarray((np.clip(self.texture, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8))
            # one material and texture file per mesh (trimesh's default names would collide between layers)
            mat = trimesh.visual.material.SimpleMaterial(image=tex, name=path.stem)
            vis = trimesh.visual.TextureVisuals(uv=uv, material=mat)
            mesh = trimesh.Trimesh(pos, faces, visual=vis, process=False)
            text, files = trimesh.exchange.obj.export_obj(mesh, include_normals=False, return_texture=True,
                                                          write_texture=False, mtl_name=f"{path.stem}.mtl")
            path.write_text(text)
            for name, data in files.items():
                (path.parent / name).write_bytes(data)
            np.savez_compressed(path.with_suffix(".labels.npz"), face_labels=self.face_labels)
            return
        cols = self.vertex_colors if self.vertex_colors is not None else self.sample_vertex_colors()
        m = trimesh.Trimesh(self.vertices, self.faces, vertex_colors=(np.clip(cols, 0, 1) ** (1 / 2.2) * 255)
                            .astype(np.uint8), process=False)
        m.export(path)
        np.savez_compressed(path.with_suffix(".labels.npz"), face_labels=self.face_labels)

    def sample_vertex_colors(self) -> np.ndarray:
        """Texture colour at each vertex (first corner that uses it)."""
        if self.vertex_colors is not None:
            return self.vertex_colors
        t = np.asarray(self.texture)
        corner_uv = np.asarray(self.uv)[np.asarray(self.face_uv)]
        uv = np.zeros((len(self.vertices), 2))
        uv[self.faces.ravel()] = corner_uv.reshape(-1, 2)
        h, w = t.shape[:2]
        x = np.clip((uv[:, 0] * w).astype(int), 0, w - 1)
        y = np.clip(((1 - uv[:, 1]) * h).astype(int), 0, h - 1)
        return t[y, x]


def sample_surface_points(meshes, n: int, rng) -> tuple:
    """(points (N,3), face normals (N,3), colours (N,3) linear, total area m²): about ``n`` points by area over
    ``meshes`` (TexturedMesh), each coloured from its mesh at the point (vertex colours interpolated, or the
    texture at the interpolated UV, nearest texel)."""
    import trimesh
    areas = np.array([trimesh.Trimesh(m.vertices, m.faces, process=False).area for m in meshes])
    counts = np.maximum(1, np.round(n * areas / areas.sum()).astype(int))
    P, N, C = [], [], []
    for m, k in zip(meshes, counts):
        tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
        pts, fid = trimesh.sample.sample_surface(tm, int(k), seed=int(rng.integers(1 << 31)))
        bary = trimesh.triangles.points_to_barycentric(tm.triangles[fid], pts)
        if m.vertex_colors is not None:
            col = np.einsum("nk,nkc->nc", bary, np.asarray(m.vertex_colors)[m.faces[fid]])
        else:
            uv = np.einsum("nk,nkc->nc", bary, np.asarray(m.uv)[np.asarray(m.face_uv)[fid]])
            t = np.asarray(m.texture)
            h, w = t.shape[:2]
            col = t[np.clip(((1 - uv[:, 1]) * h).astype(int), 0, h - 1), np.clip((uv[:, 0] * w).astype(int), 0, w - 1)]
        P.append(pts)
        N.append(tm.face_normals[fid])
        C.append(col)
    return np.concatenate(P), np.concatenate(N), np.clip(np.concatenate(C), 0, 1), float(areas.sum())

