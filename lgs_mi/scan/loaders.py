"""Scans from elsewhere: PLY / OBJ / GLB meshes with a texture or vertex colours, optional per-face or per-vertex
labels, Y-up conversion; folders written by ``lgs-mi scan``; 4D-DRESS frames (``mesh-fNNNNN.pkl`` with its labels,
texture atlas and take rotation) and THuman2.0 subject folders.

Labels: a side file ``<mesh>.labels.npz`` (``face_labels`` (F,) or ``vertex_labels`` (V,)), else every face gets
``default_label`` (1, body). Y-up inputs (most scans, SMPL-X) are rotated to lgs-mi's Z-up frame with
(x, y, z) → (x, −z, y), which keeps a subject facing +Z facing −Y.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .layered import LayeredScan
from .mesh import TexturedMesh
from .textures import srgb_to_linear

Y_UP_TO_Z_UP = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=np.float64)


def load_mesh_file(path, *, up: str = "z", default_label: int = 1, name: str | None = None) -> list:
    """Load a mesh file into TexturedMeshes, one per label present. Raises ValueError for unreadable files,
    a texture that is referenced but missing, or a labels file that does not match the mesh."""
    import trimesh
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such scan file")
    if path.suffix.lower() not in (".ply", ".obj", ".glb", ".gltf"):
        raise ValueError(f"{path}: unsupported scan format {path.suffix!r} (PLY, OBJ, GLB)")
    if up not in ("z", "y"):
        raise ValueError(f"up must be 'z' or 'y', got {up!r}")
    if path.suffix.lower() == ".obj":
        _check_obj_textures(path)
    try:
        loaded = trimesh.load(path, process=False, maintain_order=True)
    except Exception as e:  # trimesh raises many types
        raise ValueError(f"{path}: cannot read mesh ({e})") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = list(loaded.dump()) if hasattr(loaded, "dump") else list(loaded.geometry.values())
        if not geoms:
            raise ValueError(f"{path}: the file holds no mesh")
        loaded = trimesh.util.concatenate(geoms) if len(geoms) > 1 else geoms[0]
    v = np.asarray(loaded.vertices, dtype=np.float64)
    f = np.asarray(loaded.faces, dtype=np.int64)
    if up == "y":
        v = v @ Y_UP_TO_Z_UP.T
    vis = loaded.visual
    kw = {}
    if isinstance(vis, trimesh.visual.TextureVisuals) and vis.uv is not None:
        img = getattr(vis.material, "image", None) or getattr(vis.material, "baseColorTexture", None)
        if img is None:
            raise ValueError(f"{path}: has UVs but its texture image is missing (check the MTL / texture path)")
        tex = srgb_to_linear(np.asarray(img.convert("RGB"), dtype=np.float64) / 255.0)
        kw = {"uv": np.asarray(vis.uv, dtype=np.float64), "face_uv": f.copy(), "texture": tex}
    else:
        try:
            cols = np.asarray(vis.vertex_colors)[:, :3] / 255.0
        except Exception:
            cols = np.full((len(v), 3), 0.7)
        kw = {"vertex_colors": srgb_to_linear(cols)}
    labels = np.full(len(f), default_label, np.int64)
    side = path.with_suffix(".labels.npz")
    if side.is_file():
        d = np.load(side)
        if "face_labels" in d:
            labels = np.asarray(d["face_labels"], np.int64)
            if labels.shape != (len(f),):
                raise ValueError(f"{side}: {labels.shape[0]} face labels for {len(f)} faces")
        elif "vertex_labels" in d:
            vl = np.asarray(d["vertex_labels"], np.int64)
            if vl.shape != (len(v),):
                raise ValueError(f"{side}: {vl.shape[0]} vertex labels for {len(v)} vertices")
            labels = np.array([np.bincount(r).argmax() for r in vl[f]])
        else:
            raise ValueError(f"{side}: expected face_labels or vertex_labels")
    from .layered import LABELS
    bad = sorted(set(np.unique(labels).tolist()) - (set(LABELS) - {0}))
    if bad:
        raise ValueError(f"{side}: unknown labels {bad}; scan labels are {dict((k, v) for k, v in LABELS.items() if k)}")
    base = name or path.stem
    meshes = []
    for lab in np.unique(labels):
        sel = labels == lab
        meshes.append(_submesh(f"{base}_{lab}" if len(np.unique(labels)) > 1 else base, v, f, sel, int(lab), kw))
    return meshes


def _check_obj_textures(path: Path) -> None:
    """An OBJ whose material names a diffuse texture that is not there is an error, not a grey scan."""
    for line in path.read_text(errors="replace").splitlines():
        tok = line.split()
        if len(tok) >= 2 and tok[0] == "mtllib":
            mtl = path.parent / " ".join(tok[1:])
            if not mtl.is_file():
                raise ValueError(f"{path}: material library {mtl.name} is missing")
            for mline in mtl.read_text(errors="replace").splitlines():
                mt = mline.split()
                if len(mt) >= 2 and mt[0] == "map_Kd":
                    tex = mtl.parent / mt[-1]
                    if not tex.is_file():
                        raise ValueError(f"{path}: texture {tex.name} named by {mtl.name} is missing")


def _submesh(name, v, f, sel, label, kw):
    vid, inv = np.unique(f[sel], return_inverse=True)
    faces = inv.reshape(-1, 3)
    if "texture" in kw:
        # trimesh gives one uv per vertex (seams are split vertices), so corners share vertex indices
        return TexturedMesh(name, v[vid], faces, label, uv=kw["uv"][vid], face_uv=faces.copy(), texture=kw["texture"])
    return TexturedMesh(name, v[vid], faces, label, vertex_colors=kw["vertex_colors"][vid])


def load_scan(path, *, up: str = "z") -> LayeredScan:
    """A scan file (PLY / OBJ / GLB, or a 4D-DRESS frame's ``mesh-fNNNNN.pkl``), or a folder written by ``lgs-mi
    scan`` (its ``scan.json`` lists the layer files)."""
    path = Path(path)
    if path.suffix.lower() == ".pkl":
        return load_4d_dress(path)          # Y-up by the format: ``up`` is for PLY / OBJ / GLB
    if is_d4dress_take(path):
        raise ValueError(f"{path}: a 4D-DRESS take of {len(d4dress_frames(path))} frames; give one frame "
                         f"(Meshes_pkl/mesh-fNNNNN.pkl), or the folder to 'lgs-mi batch render' for all of them")
    if path.is_dir():
        meta = path / "scan.json"
        if not meta.is_file():
            raise ValueError(f"{path}: folder has no scan.json (write one with 'lgs-mi scan')")
        info = json.loads(meta.read_text())
        meshes = []
        for entry in info["layers"]:
            ms = load_mesh_file(path / entry["file"], default_label=entry["label"], name=entry["name"])
            for m in ms:
                m.meta["layer"] = entry["layer"]
            meshes += ms
        body = [m for m in meshes if m.meta.get("layer") == "inner" and m.face_labels[0] == 1]
        rest = [m for m in meshes if not (body and m is body[0])]
        scan = LayeredScan(info["name"], body[0] if body else rest.pop(0), rest, None, info.get("spec", {}))
        return scan
    meshes = load_mesh_file(path, up=up)
    for m in meshes:
        m.meta["layer"] = "outer" if m.face_labels[0] == 2 else "inner"
    body = [m for m in meshes if m.face_labels[0] == 1]
    first = body[0] if body else meshes[0]
    return LayeredScan(path.stem, first, [m for m in meshes if m is not first], None, {"name": path.stem})


# ---- 4D-DRESS ---------------------------------------------------------------------------------------------------
# Per-vertex surface labels of 4D-DRESS (its utility code: skin-0, hair-1, shoe-2, upper-3, lower-4, outer-5, shown
# in its label images with these colours).
D4DRESS_LABELS = ["skin", "hair", "shoe", "upper", "lower", "outer"]
D4DRESS_COLOURS = [[128, 128, 128], [255, 128, 0], [128, 0, 255], [180, 50, 50], [50, 180, 50], [0, 128, 255]]


def d4dress_label_map(present) -> dict:
    """4D-DRESS label → lgs-mi label. The outer garment is 'outer' when the outfit has one, else 'upper'
    (LayerGS's choice for inner outfits); skin, hair and shoes are the body (1); other clothing is inner (3)."""
    present = set(int(x) for x in present)
    outer = 5 if 5 in present else 3
    return {i: (2 if i == outer else 1 if i in (0, 1, 2) else 3) for i in range(6)}


@dataclass(frozen=True)
class D4DressFrame:
    """Where one 4D-DRESS frame's files are, by the release layout, from its mesh pickle's resolved path."""
    mesh: Path
    labels: Path        # TAKE/Semantic/labels/label-fNNNNN.pkl
    atlas: Path         # TAKE/Meshes_pkl/atlas-fNNNNN.pkl (the uv texture; some takes have vertex colours only)
    basic_info: Path    # TAKE/basic_info.pkl (scan_frames, rotation)
    name: str           # <subject>-<outfit>-<take>-f<frame>, or the file's stem outside the layout

    @classmethod
    def of(cls, mesh_pkl) -> "D4DressFrame":
        mesh = Path(mesh_pkl).resolve()
        frame = mesh.stem.replace("mesh-", "")
        take = mesh.parent.parent
        in_layout = mesh.parent.name == "Meshes_pkl" and len(mesh.parts) >= 6
        return cls(mesh, take / "Semantic" / "labels" / f"label-{frame}.pkl", mesh.parent / f"atlas-{frame}.pkl",
                   take / "basic_info.pkl", "-".join([*mesh.parts[-5:-2], frame]) if in_layout else mesh.stem)

    def files(self) -> tuple:
        """The files that make the frame's scan (those present): what a batch's input hash covers."""
        return tuple(p for p in (self.mesh, self.labels, self.atlas, self.basic_info) if p.is_file())


def is_d4dress_take(p: Path) -> bool:
    """A 4D-DRESS take folder: one holding ``Meshes_pkl/``."""
    return p.is_dir() and (p / "Meshes_pkl").is_dir()


def d4dress_takes_below(folder: Path) -> list:
    """Every 4D-DRESS take at any depth below ``folder``, sorted; a take's own sub-folders (its camera images) are
    not walked."""
    import os
    takes = []
    for root, dirs, _ in os.walk(folder):
        if "Meshes_pkl" in dirs:
            takes.append(Path(root))
            dirs.clear()
        else:
            dirs.sort()
    return sorted(takes)


def d4dress_frames(take) -> list:
    """The frames of a 4D-DRESS take folder (``TAKE/Meshes_pkl/mesh-f*.pkl``), in ``basic_info.pkl``'s
    ``scan_frames`` order when it lists them (names or numbers of frames), else by name."""
    take = Path(take)
    frames = sorted((take / "Meshes_pkl").glob("mesh-f*.pkl"))
    info = take / "basic_info.pkl"
    if info.is_file():
        listed = _read_pickle(info, "basic_info").get("scan_frames")
        if listed is not None:
            by = {p.stem.replace("mesh-f", ""): p for p in frames}
            key = lambda f: str(f).zfill(5)
            missing = [key(f) for f in listed if key(f) not in by]
            if missing:
                raise ValueError(f"{info}: scan_frames lists {len(missing)} frame(s) with no Meshes_pkl/mesh-fNNNNN.pkl"
                                 f" (first: {missing[0]})")
            frames = [by[key(f)] for f in listed]
    return frames


def _read_pickle(path: Path, what: str, kind=dict):
    """A 4D-DRESS pickle (the dataset's own format; open only files you trust, as with any pickle)."""
    import pickle
    try:
        with open(path, "rb") as fh:
            d = pickle.load(fh)
    except Exception as e:            # a truncated or foreign file: name it
        raise ValueError(f"{path}: not a readable 4D-DRESS {what} pickle ({type(e).__name__}: {e})") from None
    if not isinstance(d, kind):
        raise ValueError(f"{path}: expected a {kind.__name__} in the 4D-DRESS {what} pickle, got {type(d).__name__}")
    return d


def load_4d_dress(mesh_pkl, label_pkl=None, *, up: str = "y") -> LayeredScan:
    """A 4D-DRESS frame in the release layout (``TAKE/Meshes_pkl/mesh-fNNNNN.pkl``: vertices, faces, normals, uvs
    per vertex, and ``colors`` 0..255 in some takes; ``TAKE/Meshes_pkl/atlas-fNNNNN.pkl``: the uv texture, uint8
    (H, W, 3) with row 0 at v = 0; ``TAKE/Semantic/labels/label-fNNNNN.pkl``: ``scan_labels`` per vertex;
    ``TAKE/basic_info.pkl``: ``rotation``, a 3×3 that turns the scan to face the front, or None). The atlas is
    used when it is there (it is the source: the dataset's own viewer draws the vertex colours when a take has
    them, for speed), else the vertex colours. Y-up, metres."""
    if not Path(mesh_pkl).is_file():
        raise ValueError(f"{mesh_pkl}: no such 4D-DRESS mesh pickle")
    fr = D4DressFrame.of(mesh_pkl)
    mesh_pkl = fr.mesh
    label_pkl = fr.labels if label_pkl is None else Path(label_pkl)
    m = _read_pickle(mesh_pkl, "mesh")
    if not label_pkl.is_file():
        raise ValueError(f"{label_pkl}: the frame's labels pickle is missing (4D-DRESS's layout puts it at "
                         f"TAKE/Semantic/labels/label-fNNNNN.pkl)")
    lab = _read_pickle(label_pkl, "labels")
    for k in ("vertices", "faces"):
        if k not in m:
            raise ValueError(f"{mesh_pkl}: missing key {k!r}")
    if "scan_labels" not in lab:
        raise ValueError(f"{label_pkl}: missing key 'scan_labels'")
    v = np.asarray(m["vertices"], np.float64)
    f = np.asarray(m["faces"], np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or not len(f):
        raise ValueError(f"{mesh_pkl}: vertices must be (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"{mesh_pkl}: faces index vertices outside 0..{len(v) - 1}")
    vl = np.asarray(lab["scan_labels"], np.int64).ravel()
    if len(vl) != len(v):
        raise ValueError(f"{label_pkl}: {len(vl)} labels for {len(v)} vertices")
    if vl.min() < 0 or vl.max() > 5:
        raise ValueError(f"{label_pkl}: labels outside 0..5 ({D4DRESS_LABELS})")
    info = fr.basic_info
    rot = _read_pickle(info, "basic_info").get("rotation") if info.is_file() else None
    if rot is not None:
        rot = np.asarray(rot, np.float64)
        if rot.shape != (3, 3):
            raise ValueError(f"{info}: rotation must be a 3×3 matrix, got shape {rot.shape}")
        v = v @ rot.T
    if up == "y":
        v = v @ Y_UP_TO_Z_UP.T
    lmap = d4dress_label_map(np.unique(vl))
    face_src = np.array([np.bincount(r, minlength=6).argmax() for r in vl[f]])
    face_labels = np.vectorize(lmap.get)(face_src)
    atlas = fr.atlas
    uv = np.asarray(m["uvs"], np.float64) if "uvs" in m else None
    if atlas.is_file() and uv is not None and uv.shape == (len(v), 2):
        img = _read_pickle(atlas, "atlas", np.ndarray)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] < 3:
            raise ValueError(f"{atlas}: expected a uint8 (H, W, 3) texture, got {img.dtype} {img.shape}")
        # the atlas's row 0 is v = 0; lgs-mi's textures (as OBJ's) put v = 1 on row 0
        kw = {"uv": uv, "texture": srgb_to_linear(img[::-1, :, :3] / 255.0)}
    elif "colors" in m:
        col = np.asarray(m["colors"], np.float64)
        if col.shape[0] != len(v) or col.ndim != 2 or col.shape[1] < 3:
            raise ValueError(f"{mesh_pkl}: colors must be (V, 3 or 4) in 0..255, got {col.shape}")
        kw = {"vertex_colors": srgb_to_linear(col[:, :3] / 255.0)}
    elif atlas.is_file():
        raise ValueError(f"{mesh_pkl}: uvs must be one (u, v) per vertex, ({len(v)}, 2), for {atlas.name}; got "
                         f"{None if uv is None else uv.shape}")
    else:
        raise ValueError(f"{mesh_pkl}: neither 'colors' nor 'uvs' with an {atlas.name} beside it")
    meshes = []
    for lbl in np.unique(face_labels):
        sub = _submesh({1: "body", 2: "outer", 3: "inner"}[int(lbl)], v, f, face_labels == lbl, int(lbl), kw)
        sub.meta["layer"] = "outer" if lbl == 2 else "inner"
        meshes.append(sub)
    body = [x for x in meshes if x.face_labels[0] == 1]
    first = body[0] if body else meshes[0]
    name = fr.name
    return LayeredScan(name, first, [x for x in meshes if x is not first], None,
                       {"name": name, "source": "4d-dress",
                        "label_map": {D4DRESS_LABELS[k]: v2 for k, v2 in lmap.items()}})


def load_thuman2(folder) -> LayeredScan:
    """A THuman2.0 subject folder (``NNNN/NNNN.obj`` + material + texture): Y-up, metres, no semantic labels
    (everything is the body layer, label 1)."""
    folder = Path(folder)
    objs = sorted(folder.glob("*.obj"))
    if not objs:
        raise ValueError(f"{folder}: no .obj in this THuman2.0 folder")
    ms = load_mesh_file(objs[0], up="y", name="body")
    for x in ms:
        x.meta["layer"] = "inner"
    return LayeredScan(folder.name, ms[0], ms[1:], None, {"name": folder.name, "source": "thuman2.0"})
