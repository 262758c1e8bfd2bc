"""Where the recomposition's error lies, against stage 1: the held-out error inside the subject split by region.

Regions of each held-out view (from its label mask; disjoint, inside the subject's alpha > 0.5):
- ``rim``: the 2 px inside the silhouette;
- ``garment_edge``: the ±2 px band around the outer garment's label boundary (hem, cuffs, collar), rim excluded;
- ``skin``, ``outer``, ``inner_garment``: the interiors of each label.
For stage 1, stages 2 + 3 and stage 4 of a decomposition (and any other stage-4 folders given): the masked PSNR and,
per region, its PSNR and its share of the masked squared error. Then, inside the outer garment eroded by 2 px, the
outer layer's transmittance and its PSNR alone over white (is the gap there see-through, or the layer's own fit?).
PSNRs here pool the squared error of all views (the decomposition's scores average per-view PSNRs, after a
test-time camera alignment), so they read a little lower than ``metrics.json``'s; renders cast as many rays per
pixel as the scores (``render.render_scored``). Not a test.

  .venv/bin/python benchmarks/recomposition_regions.py RUN [--stage4 DIR ...] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

REGIONS = ("rim", "garment_edge", "outer", "skin", "inner_garment")
SKIN, OUTER, INNER_GARMENT = 1, 2, 3


def regions(alpha, labels, band: int = 2) -> dict:
    """{region: (H, W) bool} of one view (module docstring), with the whole subject and the outer garment eroded by
    ``band`` (the see-through check's pixels, rim included)."""
    from scipy import ndimage
    m = alpha > 0.5
    rim = m & ~ndimage.binary_erosion(m, iterations=band)
    outer = labels == OUTER
    core = ndimage.binary_erosion(outer, iterations=band)
    edge = ndimage.binary_dilation(outer, iterations=band) & ~core & m & ~rim
    inside = m & ~rim & ~edge
    return {"rim": rim, "garment_edge": edge, "outer": inside & outer, "skin": inside & (labels == SKIN),
            "inner_garment": inside & (labels == INNER_GARMENT), "subject": m, "garment_interior": core & m}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a finished lgs-mi decompose run")
    ap.add_argument("--stage4", nargs="*", default=[], help="more stage-4 folders (inner/outer_canonical.ply) to score")
    ap.add_argument("--json", help="write the table as JSON")
    a = ap.parse_args(argv)
    from lgs_mi import backend
    backend.init()
    import drjit as dr

    from lgs_mi.pipeline.decompose import decompose_config
    from lgs_mi.render import render_scored
    from lgs_mi.train.config import restore_config
    from lgs_mi.surfels import SurfelCloud
    from lgs_mi.train.context import SubjectContext
    run = Path(a.run)
    info = json.loads((run / "decompose.json").read_text())
    # the run's own stage-4 settings (its eval views, resolution, grid), as the decomposition scored it
    cfg = restore_config(decompose_config(info["preset"], []), info["config"]).stage4
    ctx = SubjectContext(info["data"], cfg)
    load = SurfelCloud.load_ply
    layered = lambda d: [load(Path(d) / "inner_canonical.ply"), load(Path(d) / "outer_canonical.ply")]
    clouds = {"stage 1": [load(run / "stage1" / "surfels_canonical.ply")],
              "stages 2 + 3": [load(run / "stage2" / "inner_canonical.ply"),
                               load(run / "stage3" / "outer_canonical.ply")]}
    for d in [run / "stage4", *map(Path, a.stage4)]:
        if (d / "outer_canonical.ply").is_file():
            clouds[str(d.relative_to(run)) if d.is_relative_to(run) else str(d)] = layered(d)
    white = (1.0, 1.0, 1.0)
    sse = {k: dict.fromkeys((*REGIONS, "subject"), 0.0) for k in clouds}
    px = dict.fromkeys((*REGIONS, "subject"), 0)
    thru = {k: {"transmittance": [], "sse_alone": 0.0, "sse": 0.0} for k in clouds}
    n_in = 0
    with dr.suspend_grad():
        for v in ctx.test:
            R = regions(v.alpha[..., 0], v.labels[..., 0] if v.labels.ndim == 3 else v.labels)
            inside = R["garment_interior"]
            n_in += int(inside.sum())
            for r in px:
                px[r] += int(R[r].sum())
            gt = v.rgb * v.alpha + (1 - v.alpha)
            for k, cl in clouds.items():
                scored = lambda c: render_scored(lambda cam: ctx.render(c, cam, white, exact=True), v.camera)
                err = ((scored(cl)[0] - gt) ** 2).mean(-1)
                for r in px:
                    sse[k][r] += float(err[R[r]].sum())
                thru[k]["sse"] += float(err[inside].sum())
                if len(cl) == 2:
                    rgb, alpha = scored(cl[1])
                    alone = ((rgb - gt) ** 2).mean(-1)
                    thru[k]["transmittance"].append(1 - alpha[..., 0][inside])
                    thru[k]["sse_alone"] += float(alone[inside].sum())
    db = lambda n, e: float(10 * np.log10(max(n, 1) / max(e, 1e-12)))
    table = {k: {"masked_psnr": db(px["subject"], s["subject"]),
                 **{r: {"psnr": db(px[r], s[r]), "error_share": s[r] / s["subject"]} for r in REGIONS}}
             for k, s in sse.items()}
    for k, t in thru.items():
        g = table[k]["garment_interior"] = {"psnr": db(n_in, t["sse"])}
        if t["transmittance"]:
            g.update(outer_alone_psnr=db(n_in, t["sse_alone"]),
                     outer_transmittance_mean=float(np.concatenate(t["transmittance"]).mean()))
    table["pixel_share"] = {r: px[r] / px["subject"] for r in REGIONS}
    print("pixels: " + ", ".join(f"{r} {100 * f:.0f} %" for r, f in table["pixel_share"].items()))
    for k in clouds:
        t = table[k]
        print(f"{k:24s} masked {t['masked_psnr']:.2f} | " + " | ".join(
            f"{r} {t[r]['psnr']:.1f} dB {100 * t[r]['error_share']:.0f} %" for r in REGIONS))
        g = t["garment_interior"]
        print(f"{'':24s} garment interior (eroded 2 px): {g['psnr']:.2f} dB" + (
            f"; the outer layer alone {g['outer_alone_psnr']:.2f} dB, its transmittance "
            f"{100 * g['outer_transmittance_mean']:.2f} %" if "outer_alone_psnr" in g else ""))
    if a.json:
        Path(a.json).write_text(json.dumps(table, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
