"""``lgs-mi export``: a run's layers for other tools.

- ``3dgs``: the 3D Gaussian splatting PLY layout that splat viewers read (SuperSplat, viser, gsplat.js,
  @mkkellogg/gaussian-splats-3d): ``x y z nx ny nz f_dc_0..2 f_rest_* opacity scale_0 scale_1 scale_2 rot_0..3``,
  raw values (log scales, opacity logit, quaternion w x y z, SH channel-major). A surfel is a flat Gaussian: its
  two in-plane scales are kept and the third, along the normal, is set to 1 % of the smaller one (``scale_2 =
  min(scale_0, scale_1) + ln 0.01``), so a 3DGS rasteriser draws the same disk seen face-on.
- ``2dgs``: lgs-mi's own layout (two scales and a ``layer`` property, ``lgs_mi.ply``).
- ``mesh``: a layer mesh of a decomposed run, as PLY, OBJ or GLB (by the output's suffix).

Sources: a decomposition run folder (``RUN/layers/{inner,outer,composite}_{canonical,posed}.ply`` and
``{inner,outer}_mesh.ply``), a stage run folder (its surfel PLYs), or a surfel PLY file.
"""
from __future__ import annotations

import math
from pathlib import Path

FORMATS = ("3dgs", "2dgs", "mesh")
FLAT_FRACTION = 0.01                 # the third scale of a surfel drawn as a 3D Gaussian, × the smaller scale
FLAT = math.log(FLAT_FRACTION)       # scale_2 = min(scale_0, scale_1) + ln 0.01


def _surfel_source(src: Path, layer: str, pose: str) -> Path:
    if src.is_file():
        return src
    cand = src / "layers" / f"{layer}_{pose}.ply"
    if cand.is_file():
        return cand
    plys = sorted(p for p in src.glob("*.ply") if pose in p.name and not p.name.startswith("dummy_")) \
        if src.is_dir() else []     # a stage folder's frozen dummy layer is not one of its results
    if len(plys) == 1:
        return plys[0]
    raise ValueError(f"{src}: no {layer} layer in the {pose} pose (expected {cand}"
                     + (f", or one of {[p.name for p in plys]} by name" if plys else "") + ")")


def write_3dgs_ply(path, d: dict) -> None:
    """A surfel dict (``lgs_mi.ply`` keys) as a 3DGS PLY (rows from ``ply.surfel_array``), through plyfile."""
    from plyfile import PlyData, PlyElement

    from .ply import surfel_array
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    PlyData([PlyElement.describe(surfel_array(d, third_scale=FLAT), "vertex")], text=False,
            comments=["lgs-mi surfels as flat 3D Gaussians (scale_2 = 1% of the smaller scale)"]).write(str(path))


def export_run(src, fmt: str, out, layer: str = "composite", pose: str = "canonical") -> Path:
    """Write ``out`` from a run folder or surfel PLY; returns the written path."""
    from .ply import read_surfel_ply, write_surfel_ply
    src, out = Path(src), Path(out)
    if fmt not in FORMATS:
        raise ValueError(f"export: format must be one of {FORMATS}, got {fmt!r}")
    if layer not in ("inner", "outer", "composite"):
        raise ValueError(f"export: layer must be inner, outer or composite, got {layer!r}")
    if pose not in ("canonical", "posed"):
        raise ValueError(f"export: pose must be canonical or posed, got {pose!r}")
    if not src.exists():
        raise ValueError(f"export: {src} does not exist")
    if out.exists() and out.is_dir():
        raise ValueError(f"export: {out} is a folder; give a file name")
    if fmt == "mesh":
        import trimesh
        if layer == "composite":
            raise ValueError("export --format mesh: choose --layer inner or outer (each layer has its own mesh)")
        m = src / "layers" / f"{layer}_mesh.ply"
        if not m.is_file():
            raise ValueError(f"{src}: no layer mesh {m} (a decomposition run writes it)")
        if out.suffix.lower() not in (".ply", ".obj", ".glb"):
            raise ValueError(f"export: mesh output must end in .ply, .obj or .glb, got {out.name}")
        out.parent.mkdir(parents=True, exist_ok=True)
        trimesh.load(m, process=False).export(out)
        return out
    d = read_surfel_ply(_surfel_source(src, layer, pose))
    if fmt == "3dgs":
        write_3dgs_ply(out, d)
    else:
        write_surfel_ply(out, d)
    return out
