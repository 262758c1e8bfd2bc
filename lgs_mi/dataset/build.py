"""A dataset from a scene spec or from a scan: what ``lgs-mi dataset``, ``lgs-mi render`` and ``lgs-mi batch render``
run (the scan is built or loaded, rendered by ``writer.write_dataset``, then every frame is checked)."""
from __future__ import annotations

from pathlib import Path


def dataset_from_spec(spec: dict, out, res: int | None = None, shading: str = "lit", force: bool = False,
                      where: str = "scene spec", progress=print, bars: bool = True) -> dict:
    """Build the layered scan of a validated scene spec and render its dataset into ``out``; the writer's metadata
    with the dataset check's ``check_ok`` and ``problems``. The output is refused before the scan is built."""
    from ..scan.layered import build_scan
    from .check import check_dataset
    from .rig import rig_from_spec
    from .writer import prepare_output, spec_hash, write_dataset
    out = Path(out)
    rig = rig_from_spec(spec, res, where=where)
    prepare_output(out, spec_hash(spec, rig, shading), force)
    progress(f"building scan {spec['name']} ...")
    meta = write_dataset(build_scan(spec), out, rig, shading=shading, force=force, progress=bars)
    r = check_dataset(out)
    return {**meta, "check_ok": bool(r["ok"]), "problems": list(r["problems"])}


def dataset_from_scan(scan_path, out, res: int = 256, up: str = "z", shading: str = "lit", force: bool = False,
                      bars: bool = True) -> dict:
    """Render a scan file (PLY / OBJ / GLB, a 4D-DRESS frame's ``mesh-fNNNNN.pkl``) or ``lgs-mi scan`` folder into a
    dataset in ``out``."""
    from ..scan.loaders import load_scan
    from .rig import RigConfig
    from .writer import write_dataset
    rig = RigConfig(resolution=res)
    rig.validate("--res")
    return write_dataset(load_scan(scan_path, up=up), out, rig, shading=shading, force=force, progress=bars)
