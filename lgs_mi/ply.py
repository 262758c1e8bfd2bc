"""Surfel PLY files in the 2DGS/3DGS layout plus a ``layer`` property.

Vertex properties, all float32 except ``layer`` (uint8): ``x y z nx ny nz f_dc_0..2 f_rest_0..M-1 opacity
scale_0 scale_1 rot_0..3 layer``, raw pre-activation values (log scales, opacity logit, quaternion w x y z).
``f_rest`` is channel-major, as 3DGS writes it: index c·(C−1) + (i−1) holds channel c of SH coefficient i.
Splat viewers that read 2DGS files open these; 3DGS files (with ``scale_2``) load too, the third scale is
dropped. Reading goes through plyfile (binary or ASCII); writing is one structured array.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

def surfel_array(d: dict, third_scale: float | None = None) -> np.ndarray:
    """The vertex rows of a surfel dict: the 2DGS layout plus ``layer``, or with ``third_scale`` (a log-ratio) the
    3DGS layout: ``scale_2 = min(scale_0, scale_1) + third_scale`` instead of ``layer`` (``lgs_mi.export``)."""
    n = d["means"].shape[0]
    c = d["sh"].shape[1]
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * (c - 1))]
    names += ["opacity", "scale_0", "scale_1"] + (["scale_2"] if third_scale is not None else [])
    names += ["rot_0", "rot_1", "rot_2", "rot_3"]
    dtype = [(nm, "<f4") for nm in names] + ([("layer", "u1")] if third_scale is None else [])
    arr = np.zeros(n, dtype=dtype)
    arr["x"], arr["y"], arr["z"] = np.asarray(d["means"]).T
    sh = np.asarray(d["sh"])
    for ch in range(3):
        arr[f"f_dc_{ch}"] = sh[:, 0, ch]
        for i in range(1, c):
            arr[f"f_rest_{ch * (c - 1) + i - 1}"] = sh[:, i, ch]
    ls = np.asarray(d["log_scales"])
    arr["opacity"] = d["opacity_logits"]
    arr["scale_0"], arr["scale_1"] = ls.T
    q = np.asarray(d["quats"])
    if third_scale is None:
        if d["layers"].max(initial=0) > 255:
            raise ValueError("layer labels above 255 do not fit the PLY 'layer' uchar property")
        arr["layer"] = d["layers"]
    else:
        arr["scale_2"] = ls.min(1) + third_scale
        q = q / np.linalg.norm(q, axis=1, keepdims=True)   # viewers take the quaternion as given
    for i in range(4):
        arr[f"rot_{i}"] = q[:, i]
    return arr


def write_surfel_ply(path, d: dict) -> None:
    arr = surfel_array(d)
    names = [nm for nm in arr.dtype.names if nm != "layer"]
    header = ["ply", "format binary_little_endian 1.0", "comment lgs-mi 2D Gaussian surfels (2DGS layout + layer)",
              f"element vertex {len(arr)}"]
    header += [f"property float {nm}" for nm in names] + ["property uchar layer", "end_header"]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(arr.tobytes())
    tmp.replace(path)


def read_surfel_ply(path) -> dict:
    """Read a surfel PLY (any PLY format plyfile reads; one ``vertex`` element of scalar properties)."""
    from plyfile import PlyData
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such surfel PLY file")
    try:
        ply = PlyData.read(str(path))
    except Exception as e:  # plyfile raises PlyParseError, ValueError, EOFError ... for damaged files
        raise ValueError(f"{path}: not a readable PLY file ({type(e).__name__}: {e})") from None
    if [el.name for el in ply.elements] != ["vertex"]:
        raise ValueError(f"{path}: a surfel PLY has a single 'vertex' element, found "
                         f"{[el.name for el in ply.elements]}")
    arr = ply["vertex"].data
    if any(arr.dtype[nm].subdtype is not None or arr.dtype[nm] == object for nm in arr.dtype.names):
        raise ValueError(f"{path}: list properties are not supported in surfel PLYs")
    n = len(arr)
    names = set(arr.dtype.names)
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
            "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [nm for nm in need if nm not in names]
    if missing:
        raise ValueError(f"{path}: missing surfel properties {missing}")
    rest = sorted((nm for nm in names if nm.startswith("f_rest_")), key=lambda s: int(s.split("_")[-1]))
    if len(rest) % 3:
        raise ValueError(f"{path}: {len(rest)} f_rest properties is not a multiple of 3")
    c = 1 + len(rest) // 3
    if c not in (1, 4, 9, 16):
        raise ValueError(f"{path}: {c} SH coefficients per channel is not (d+1)^2 for d in 0..3")
    g = lambda nm: arr[nm].astype(np.float64)
    sh = np.zeros((n, c, 3))
    for ch in range(3):
        sh[:, 0, ch] = g(f"f_dc_{ch}")
        for i in range(1, c):
            sh[:, i, ch] = g(f"f_rest_{ch * (c - 1) + i - 1}")
    return {
        "means": np.stack([g("x"), g("y"), g("z")], 1),
        "quats": np.stack([g(f"rot_{i}") for i in range(4)], 1),
        "log_scales": np.stack([g("scale_0"), g("scale_1")], 1),
        "opacity_logits": g("opacity"),
        "sh": sh,
        "layers": arr["layer"].astype(np.int64) if "layer" in names else np.zeros(n, np.int64),
    }
