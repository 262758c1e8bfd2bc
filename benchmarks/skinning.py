"""How far reposing's skinning puts a garment from where the generator puts it, with nothing learnt in between.

For every garment of a scene spec: the generator's garment in the capture pose, brought to canonical space as the
training's skinning grid would (the fixed point x with Poser(x) = the capture garment, 30 rounds), is posed to each
pose two ways and compared vertex by vertex (its outer sheet) with the generator's garment in that pose:
- ``grid``: the training's skinning grid from canonical space (how ``lgs-mi repose`` posed the layers until
  2026-12-24);
- ``transfer``: weights transferred from the canonical body (``mesh.skinning.transfer_weights``), posed by LBS
  from the capture pose (how it poses them now);
- ``generator``: the generator's own weights of each vertex (every bone), posed by LBS from the capture pose: what
  a perfect transfer would reach.
RMS, 99th percentile and maximum of the distances in mm, and the share of vertices that took their closest body
point's weights. Not a test: the generator's own fix-up of each pose (``scan.garments.fix_penetration``) moves a
few vertices that no skinning follows.

  .venv/bin/python benchmarks/skinning.py scenes/male_tshirt_trousers.yaml [--poses arms_raised seated_bend]
                                          [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def distances(spec: dict, poses: list[str]) -> dict:
    from lgs_mi import backend
    backend.init()
    from lgs_mi.body import body_model
    from lgs_mi.body.canonical import Poser, SkinningGrid
    from lgs_mi.mesh.skinning import SkinWeights, lbs, transfer_weights
    from lgs_mi.pipeline.repose import gt_scan
    cap, ph = spec["subject"]["pose"], spec["subject"]["phenotype"]
    bm = body_model()
    can = bm.instance(ph, "canonical")
    grid = SkinningGrid.build(can.vertices, can.weights, resolution=96)
    T = {p: bm.instance(ph, p).bone_transforms for p in [cap, *poses]}
    scans = {p: gt_scan(spec, p) for p in ["canonical", cap, *poses]}
    to_cap = Poser(grid, can.bone_transforms, T[cap])
    out = {}
    for gi, g in enumerate(scans[cap].garments):
        nv = len(g.vertices) // 2                   # the outer sheet of the garment's shell
        faces = g.faces[: g.meta["outer_faces"]]
        x_cap = g.vertices[:nv]
        x = scans["canonical"].garments[gi].vertices[:nv].copy()
        for _ in range(30):
            x -= to_cap.pose_numpy(x) - x_cap
        skin = transfer_weights(x, faces, can.vertices, can.faces, can.weights)
        nb = g.weights.shape[1]
        own = SkinWeights(np.tile(np.arange(nb), (nv, 1)), g.weights[:nv], np.ones(nv, bool))
        rows = {"accepted": float(skin.accepted.mean()),
                "unposed_residual_mm": float(1000 * np.linalg.norm(to_cap.pose_numpy(x) - x_cap, axis=1).max())}
        for p in poses:
            gt = scans[p].garments[gi].vertices[:nv]
            for how, y in (("grid", Poser(grid, can.bone_transforms, T[p]).pose_numpy(x)),
                           ("transfer", lbs(x_cap, skin, T[cap], T[p])), ("generator", lbs(x_cap, own, T[cap], T[p]))):
                d = 1000 * np.linalg.norm(y - gt, axis=1)
                rows[f"{p}_{how}"] = {"rms_mm": float(np.sqrt((d ** 2).mean())),
                                      "p99_mm": float(np.percentile(d, 99)), "max_mm": float(d.max())}
        out[g.name] = rows
    return out


def main(argv=None):
    from lgs_mi.scan.layered import load_spec
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("spec")
    ap.add_argument("--poses", nargs="+", default=["arms_raised", "seated_bend"])
    ap.add_argument("--json", default="")
    a = ap.parse_args(argv)
    r = distances(load_spec(a.spec), a.poses)
    for g, rows in r.items():
        print(f"{g}: {100 * rows['accepted']:.1f} % of the vertices took their closest body point's weights")
        for p in a.poses:
            print("  " + p + ": " + "; ".join(
                f"{how} rms {rows[f'{p}_{how}']['rms_mm']:.2f} p99 {rows[f'{p}_{how}']['p99_mm']:.2f} "
                f"max {rows[f'{p}_{how}']['max_mm']:.2f} mm" for how in ("grid", "transfer", "generator")))
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1))


if __name__ == "__main__":
    main()
