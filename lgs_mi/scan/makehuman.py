"""MakeHuman ``.mhclo`` garments (obj + mhclo + mhmat + diffuse texture) fitted onto any Anny body.

A ``.mhclo`` binds each garment vertex to three vertices of the MakeHuman hm08 base mesh (19,158 vertices,
clothing helpers included) with barycentric weights, plus an offset (d_x, d_y, d_z) in MakeHuman's frame (Y up,
Z front, decimetres) scaled per axis by ``|v_a − v_b|`` along that axis over the reference value of the
``x_scale / y_scale / z_scale`` lines. Anny's ``anny-full`` topology keeps every hm08 vertex in order, so the
binding is evaluated on the shaped and posed Anny base mesh (Z up, −Y front: MakeHuman x, y, z map to Anny
x, z, −y). The garment gets skinning weights interpolated with the same barycentric weights, so it re-poses with
the body. ``delete_verts`` lists the base vertices the garment hides; they are hidden in the combined scan only.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .mesh import TexturedMesh
from .textures import srgb_to_linear


def parse_mhclo(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such .mhclo file")
    scales, refs, weights, offsets, delete = {}, [], [], [], []
    obj = material = None
    mode = None
    for n, raw in enumerate(path.read_text(errors="replace").splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tok = line.split()
        key = tok[0]
        if key in ("x_scale", "y_scale", "z_scale"):
            scales[key[0]] = (int(tok[1]), int(tok[2]), float(tok[3]))
        elif key == "obj_file":
            obj = tok[1]
        elif key == "material":
            material = tok[1]
        elif key == "verts":
            mode = "verts"
        elif key == "delete_verts":
            mode = "delete"
        elif mode == "verts" and tok[0].lstrip("-").isdigit() and len(tok) in (1, 9):
            if len(tok) == 1:
                refs.append([int(tok[0])] * 3)
                weights.append([1.0, 0.0, 0.0])
                offsets.append([0.0, 0.0, 0.0])
            else:
                refs.append([int(t) for t in tok[:3]])
                weights.append([float(t) for t in tok[3:6]])
                offsets.append([float(t) for t in tok[6:9]])
        elif mode == "delete":
            i = 0
            while i < len(tok):
                if i + 2 < len(tok) and tok[i + 1] == "-":
                    delete.extend(range(int(tok[i]), int(tok[i + 2]) + 1))
                    i += 3
                else:
                    delete.append(int(tok[i]))
                    i += 1
        elif mode == "verts":
            mode = None  # another keyword ends the block
    if obj is None:
        raise ValueError(f"{path}: no obj_file line")
    if set(scales) != {"x", "y", "z"}:
        raise ValueError(f"{path}: needs x_scale, y_scale and z_scale lines")
    if not refs:
        raise ValueError(f"{path}: no vertex bindings after 'verts'")
    return {"obj_file": obj, "material": material, "scales": scales, "refs": np.array(refs, np.int64),
            "weights": np.array(weights), "offsets": np.array(offsets), "delete_verts": np.array(delete, np.int64)}


def parse_obj(path):
    """Vertices (V,3), texture coordinates (T,2), triangles (F,3) and their uv corners (F,3), in file order
    (quads and polygons fanned)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: garment obj not found")
    v, vt, f, fuv = [], [], [], []
    for line in path.read_text(errors="replace").splitlines():
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "v":
            v.append([float(x) for x in tok[1:4]])
        elif tok[0] == "vt":
            vt.append([float(x) for x in tok[1:3]])
        elif tok[0] == "f":
            corners = [c.split("/") for c in tok[1:]]
            vi = [int(c[0]) - 1 for c in corners]
            ti = [int(c[1]) - 1 if len(c) > 1 and c[1] else -1 for c in corners]
            for k in range(1, len(vi) - 1):
                f.append([vi[0], vi[k], vi[k + 1]])
                fuv.append([ti[0], ti[k], ti[k + 1]])
    return np.array(v), np.array(vt), np.array(f, np.int64), np.array(fuv, np.int64)


def diffuse_texture(mhmat: Path) -> Path:
    for line in mhmat.read_text(errors="replace").splitlines():
        tok = line.split()
        if tok and tok[0] == "diffuseTexture":
            return mhmat.parent / Path(tok[1]).name
    raise ValueError(f"{mhmat}: no diffuseTexture line")


def _scale(base, spec):
    """Metres per MakeHuman offset unit along one MakeHuman axis, from the posed Anny base mesh."""
    a, b, ref = spec
    return base[a] - base[b], ref


def fit_positions(clo: dict, base: np.ndarray) -> np.ndarray:
    """Garment vertex positions for base-mesh vertices ``base`` (19158,3) in Anny's frame."""
    refs, w, d = clo["refs"], clo["weights"], clo["offsets"]
    if refs.max() >= len(base):
        raise ValueError(f"mhclo binds base vertex {refs.max()} but the base mesh has {len(base)}")
    # MakeHuman axis -> Anny axis (x -> x, y(up) -> z, z(front) -> -y)
    axes = {"x": (0, 1.0), "y": (2, 1.0), "z": (1, -1.0)}
    off = np.zeros((len(refs), 3))
    for k, (mh_axis, (ax, sign)) in enumerate(axes.items()):
        a, b, ref = clo["scales"][mh_axis]
        s = abs(base[a, ax] - base[b, ax]) / ref
        off[:, ax] += sign * d[:, k] * s
    return np.einsum("nk,nkd->nd", w, base[refs]) + off


def load_mhclo_garment(mhclo_path, base_posed, base_rest, base_weights, *, label: int = 2,
                       layer: str = "outer") -> tuple[TexturedMesh, np.ndarray]:
    """Fit a MakeHuman garment onto posed / rest base meshes; returns (garment, base vertices to hide)."""
    mhclo_path = Path(mhclo_path)
    clo = parse_mhclo(mhclo_path)
    v, vt, f, fuv = parse_obj(mhclo_path.parent / clo["obj_file"])
    if len(v) != len(clo["refs"]):
        raise ValueError(f"{mhclo_path}: {len(clo['refs'])} bindings for {len(v)} obj vertices")
    if (fuv < 0).any() or len(vt) == 0:
        raise ValueError(f"{mhclo_path.parent / clo['obj_file']}: faces without texture coordinates")
    tex_path = diffuse_texture(mhclo_path.parent / clo["material"]) if clo["material"] else None
    if tex_path is None or not tex_path.is_file():
        raise ValueError(f"{mhclo_path}: diffuse texture {tex_path} is missing")
    from PIL import Image
    tex = srgb_to_linear(np.asarray(Image.open(tex_path).convert("RGB"), dtype=np.float64) / 255.0)
    weights = np.einsum("nk,nkb->nb", clo["weights"], base_weights[clo["refs"]])
    weights /= weights.sum(1, keepdims=True)
    rest = fit_positions(clo, base_rest)
    g = TexturedMesh(mhclo_path.stem, fit_positions(clo, base_posed), f, label, uv=vt, face_uv=fuv, texture=tex,
                     weights=weights, meta={"kind": "makehuman", "layer": layer, "rest_vertices": rest,
                                            "source": str(mhclo_path)})
    return g, clo["delete_verts"]
