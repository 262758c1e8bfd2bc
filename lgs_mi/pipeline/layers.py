"""The decomposition's products and their scores: layer PLYs (canonical and posed), canonical layer meshes, the
evaluation against the dataset's ground truth, and the report.

Measured (on every held-out view the stages evaluate; metrics.json says how many):
- recomposition: inner + outer against the test images, PSNR / SSIM over the full image and the subject (the layers
  of stage 4 when it is on, with stage 2's inner + stage 3's outer beside them as ``before_stage4``);
- the inner layer alone against ``gt/body``, in the visible and in the garment-hidden region
  (``train.evaluate``), beside the same for the stage-1 coarse inner layer (stage-1 surfels not in the garment);
- the outer layer alone against ``gt/garment``: PSNR / SSIM and the IoU of its alpha;
- body-under-garment surface error: area samples of the GT canonical inner layer (body + inner garments, labels
  1 and 3 of ``gt/meshes/canonical/scan.ply``) that the GT garment covers — a ray along the outward normal meets the
  GT garment within ``COVER_DISTANCE`` — and their distance to the inner layer's TSDF mesh: mean / std / max (m),
  the paper's Table 3b; the same for the stage-1 mesh as the baseline;
- the outer surfels' distance to the GT canonical garment mesh (median, 99th percentile).

The recompositions that stages 2, 3 and 4 scored at their end (``recorded_composite``) are taken from their
``metrics.json`` where the views, rays per pixel and render settings are this step's; anything else is evaluated here.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

COVER_DISTANCE = 0.08   # m: a GT inner point counts as under the garment if its normal ray meets it this close


def _ray_hits(vertices, faces, origins, directions, tmax: float) -> np.ndarray:
    """Whether rays meet the mesh within ``tmax`` (Mitsuba ray casting, as the garment vote's ``face_ids``)."""
    import drjit as dr
    import mitsuba as mi

    from ..dataset.mitsuba_gt import GTScene
    from ..scan.mesh import TexturedMesh
    scene = GTScene([TexturedMesh("m", vertices, faces, 2, vertex_colors=np.zeros_like(vertices))]).scene
    f32 = lambda a, i: mi.Float(np.ascontiguousarray(a[:, i], np.float32))
    ray = mi.Ray3f(mi.Point3f(*[f32(origins, i) for i in range(3)]), mi.Vector3f(*[f32(directions, i) for i in range(3)]))
    ray.maxt = mi.Float(tmax)
    hit = scene.ray_test(ray)
    dr.eval(hit)
    return np.asarray(hit, bool)


def surface_errors(pred_v, pred_f, gt, samples: int = 200000, dense: int = 1000000) -> dict:
    """Distances (m) from GT inner-layer samples under the GT garment to a predicted mesh (module docstring)."""
    import trimesh

    from ..mesh.nearest import nearest
    v, f, lab = gt
    inner = trimesh.Trimesh(v, f[(lab == 1) | (lab == 3)], process=False)
    gar_f = f[lab == 2]
    if len(gar_f) == 0 or len(pred_f) == 0:
        return {}
    pts, fid = trimesh.sample.sample_surface(inner, samples, seed=0)
    nrm = inner.face_normals[fid]
    covered = _ray_hits(v, gar_f, pts + 1e-4 * nrm, nrm, COVER_DISTANCE)
    q, _ = trimesh.sample.sample_surface(trimesh.Trimesh(pred_v, pred_f, process=False), dense, seed=1)
    d, _ = nearest(q, pts[covered])
    return {"mean_m": float(d.mean()), "std_m": float(d.std()), "max_m": float(d.max()),
            "p99_m": float(np.percentile(d, 99)), "covered_fraction": float(covered.mean()),
            "points": int(covered.sum())}


def outer_distance(means, gt, dense: int = 1000000) -> dict:
    import trimesh

    from ..mesh.nearest import nearest
    v, f, lab = gt
    gf = f[lab == 2]
    if len(gf) == 0:
        return {}
    s, _ = trimesh.sample.sample_surface(trimesh.Trimesh(v, gf, process=False), dense, seed=2)
    d, _ = nearest(s, means)
    return {"median_m": float(np.median(d)), "p99_m": float(np.percentile(d, 99)),
            "within_0.02_m": float((d <= 0.02).mean())}


def layer_meshes(inner, composite, resolution: int) -> dict:
    """{'inner': the TSDF mesh of the inner surfels, 'outer': the faces of the composite's TSDF mesh that its label
    renders vote outer (``mesh.garment.layer_faces``: one sheet, not the hollow slab of the outer surfels alone)}."""
    from ..mesh.garment import layer_faces, submesh
    from ..mesh.tsdf import extract_mesh
    from ..train.stages.base import OUTER
    vi, fi, _ = extract_mesh(inner, resolution=resolution)
    vc, fc, _ = extract_mesh(composite, resolution=resolution)
    keep = layer_faces(vc, fc, composite, OUTER, resolution=resolution)
    return {"inner": (vi, fi), "outer": submesh(vc, fc, keep)}


def skin_weights(layer: str, can, grid, vertices, faces) -> dict:
    """A layer mesh's skinning weights (``mesh.skinning.layer_weights``, which ``lgs-mi repose`` computes again from the
    saved mesh and applies to it in the capture pose, where the training's grid puts it): per
    vertex the 8 largest (``bones`` indices into ``bone_labels``, ``weights`` rows summing to 1) and whether it took
    its closest body point's weights (``accepted``; else inpainted; all true for the inner layer's grid weights)."""
    from ..mesh.skinning import layer_weights
    s = layer_weights(layer, vertices, faces, can, grid)
    return {"bones": s.bones, "weights": s.weights, "accepted": s.accepted, "bone_labels": np.array(can.bone_labels)}


def write_layers(data, run: Path, cfg, progress=print) -> dict:
    import trimesh

    from ..surfels import SurfelCloud
    from ..train.context import SubjectContext
    from ..train.evaluate import evaluate_composite, evaluate_layers
    from ..train.stages.base import INNER, OUTER
    data = Path(data)
    out = run / "layers"
    out.mkdir(exist_ok=True)
    ctx = SubjectContext(data, cfg.stage3)
    load = lambda d, name, layer: SurfelCloud.load_ply(d / f"{name}_canonical.ply").with_layer(layer)
    # the final layers: stage 4's when it is on, else stage 2's inner and stage 3's outer
    inner_dir, outer_dir = (run / "stage4",) * 2 if cfg.stage4.enabled else (run / "stage2", run / "stage3")
    inner, outer = load(inner_dir, "inner", INNER), load(outer_dir, "outer", OUTER)
    inner2 = load(run / "stage2", "inner", INNER) if inner_dir != run / "stage2" else inner
    comp = SurfelCloud.concat([inner, outer])
    for name, c in (("inner", inner), ("outer", outer), ("composite", comp)):
        c.save_ply(out / f"{name}_canonical.ply")
        ctx.poser.pose_cloud(c).save_ply(out / f"{name}_posed.ply")
    progress("  layer meshes (TSDF of the inner surfels; the garment's sheet of the composite's TSDF)")
    meshes = layer_meshes(inner, comp, cfg.mesh_resolution)
    for name, (v, f) in meshes.items():
        # the PLY keeps float32 vertices: the weights are those of the vertices it keeps, as reposing reads them
        # (the nearest body point can switch within a float32 step)
        v = np.asarray(v, np.float32).astype(np.float64)
        trimesh.Trimesh(v, f, process=False).export(out / f"{name}_mesh.ply")
        np.savez_compressed(out / f"{name}_mesh_skin.npz", **skin_weights(name, ctx.can, ctx.grid, v, f))
    progress("  held-out evaluation of the composite and of each layer")
    ev = run / "eval"
    # the stage of the final outer layer (stage 4, or stage 3 beside stage 2's inner) scored these layers at its end
    composite = recorded_composite(outer_dir, ctx, ev) or evaluate_composite(ctx, [inner, outer], ev)
    layers = evaluate_layers(ctx, inner, outer, ev, prefix="layers_")
    coarse_p = run / "stage1" / "mesh" / "inner_surfels.ply"
    coarse = evaluate_layers(ctx, SurfelCloud.load_ply(coarse_p).with_layer(INNER)) if coarse_p.is_file() else {}
    # stage 2 alone: the inner layer with the coarse garment it was trained beside (the ablation "without stage 3")
    coarse_outer = SurfelCloud.load_ply(run / "stage1" / "mesh" / "garment_surfels.ply").with_layer(OUTER)
    s2_comp = recorded_composite(run / "stage2", ctx) or evaluate_composite(ctx, [inner2, coarse_outer])
    s2_outer = evaluate_layers(ctx, inner2, coarse_outer).get("mean", {})
    s1 = json.loads((run / "stage1" / "metrics.json").read_text())
    metrics = {"views": len(ctx.test), "rays_per_side": composite["rays_per_side"], "composite": composite["mean"],
               "layers": layers.get("mean", {}),
               "layer_views": layers.get("views", 0), "stage1_composite": s1["final"]["mean"],
               "stage1_rays_per_side": s1["final"].get("rays_per_side", 1),   # a run scored before 2 x 2: 1
               "stage1_coarse_inner": coarse.get("mean", {}),
               "stage2_only": {"composite": s2_comp["mean"],
                               "outer": {k: v for k, v in s2_outer.items() if k.startswith("outer_")}},
               "surfels": {"inner": len(inner), "outer": len(outer)}}
    if inner is not inner2:     # stage 4's ablation: the layers of stages 2 and 3 as they came
        before = [inner2, load(run / "stage3", "outer", OUTER)]
        b4 = recorded_composite(run / "stage3", ctx) or evaluate_composite(ctx, before)
        metrics["before_stage4"] = {"composite": b4["mean"],
                                    "layers": evaluate_layers(ctx, *before).get("mean", {})}
    from ..mesh.evaluate import load_gt_scan
    gt = load_gt_scan(data, "canonical")
    if gt is not None:
        progress("  surface errors against the GT canonical layers")
        metrics["body_under_garment"] = surface_errors(*meshes["inner"], gt)
        s1_mesh = trimesh.load(run / "stage1" / "mesh" / "canonical.ply", process=False)
        metrics["body_under_garment_stage1_mesh"] = surface_errors(np.asarray(s1_mesh.vertices),
                                                                   np.asarray(s1_mesh.faces), gt)
        metrics["outer_to_gt_garment"] = outer_distance(np.asarray(outer.means.numpy(), np.float64), gt)
    from ..mesh.pictures import mesh_pictures
    mesh_pictures([(*meshes["inner"], [0.6, 0.6, 0.6])], out, "inner_mesh")
    mesh_pictures([(*meshes["inner"], [0.6, 0.6, 0.6]), (*meshes["outer"], [0.1, 0.6, 0.15])], out, "layers_mesh")
    _report(run, data, metrics, layers)
    return metrics


def recorded_composite(stage_dir: Path, ctx, out_dir: Path | None = None) -> dict | None:
    """The final held-out scores a stage recorded for its layers (its ``metrics.json``'s 'final': what
    ``evaluate_composite`` returned at its end, ``train.run``) where they are what ``evaluate_composite(ctx, those
    layers)`` gives here: the same dataset, views, rays per pixel and render settings (``HELD_OUT_FIELDS``). With
    ``out_dir``, the stage's images of those views are copied there. None where any of it differs or is missing:
    evaluate again (a stage scored with other rays, e.g. one ray per pixel before 2 × 2, is scored anew)."""
    import shutil

    from ..render import SCORED_RAYS_PER_SIDE
    from ..train.context import HELD_OUT_FIELDS
    m_p, c_p = stage_dir / "metrics.json", stage_dir / "config.json"
    if not (m_p.is_file() and c_p.is_file()):
        return None
    final, info = json.loads(m_p.read_text()).get("final", {}), json.loads(c_p.read_text())
    conf, names = info.get("config", {}), [v.name for v in ctx.test]
    if (final.get("rays_per_side") != SCORED_RAYS_PER_SIDE or [r.get("view") for r in final.get("views", [])] != names
            or Path(info.get("data", "")) != ctx.data_dir.resolve()
            or any(conf.get(k) != getattr(ctx.cfg, k) for k in HELD_OUT_FIELDS)):
        return None
    if out_dir is not None:
        shots = [stage_dir / "eval" / f"{n}.png" for n in names]
        if not all(p.is_file() for p in shots):
            return None
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        for p in shots:
            shutil.copyfile(p, Path(out_dir) / p.name)
    return final


def _fmt(d: dict, k: str, unit: str = "", scale: float = 1.0, nd: int = 2) -> str:
    return f"{scale * d[k]:.{nd}f}{unit}" if k in d else "–"


def _report(run: Path, data: Path, m: dict, layers: dict) -> None:
    from ..report import HtmlReport
    rep = HtmlReport(f"lgs-mi decompose: {data.name}")
    rep.p(f"Orbit the layers in the browser (inner, outer, poses, the GT scan, the cameras): lgs-mi view {run}")
    c, s1, L, cz = m["composite"], m["stage1_composite"], m["layers"], m["stage1_coarse_inner"]
    s2c, s2o = m["stage2_only"]["composite"], m["stage2_only"]["outer"]
    n1 = m.get("stage1_rays_per_side", 1)
    s1_rays = "" if n1 == m["rays_per_side"] else f" (scored at {n1} × {n1} rays per pixel)"
    rep.p(f"Held-out views: {m['views']} (layer renders on {m['layer_views']}). Inner layer {m['surfels']['inner']} "
          f"surfels, outer layer {m['surfels']['outer']} surfels.")
    rows = [["recomposition (inner + outer) vs GT image", _fmt(c, "psnr"), _fmt(c, "psnr_masked"),
             _fmt(c, "ssim", nd=4), _fmt(c, "ssim_masked", nd=4)],
            [f"stage 1 alone (one layer) vs GT image{s1_rays}", _fmt(s1, "psnr"), _fmt(s1, "psnr_masked"),
             _fmt(s1, "ssim", nd=4), _fmt(s1, "ssim_masked", nd=4)],
            ["inner alone vs gt/body (full | visible)", _fmt(L, "inner_psnr"), _fmt(L, "inner_psnr_visible"),
             _fmt(L, "inner_ssim", nd=4), _fmt(L, "inner_ssim_visible", nd=4)],
            ["inner alone vs gt/body, garment-hidden region", "", _fmt(L, "inner_psnr_hidden"), "",
             _fmt(L, "inner_ssim_hidden", nd=4)],
            ["stage-1 coarse inner, garment-hidden region", "", _fmt(cz, "inner_psnr_hidden"), "",
             _fmt(cz, "inner_ssim_hidden", nd=4)],
            ["outer alone vs gt/garment", _fmt(L, "outer_psnr"), f"IoU {_fmt(L, 'outer_iou', nd=3)}",
             _fmt(L, "outer_ssim", nd=4), ""],
            ["stage 2 alone: recomposition with the coarse garment", _fmt(s2c, "psnr"), _fmt(s2c, "psnr_masked"),
             _fmt(s2c, "ssim", nd=4), _fmt(s2c, "ssim_masked", nd=4)],
            ["stage 2 alone: coarse garment vs gt/garment", _fmt(s2o, "outer_psnr"),
             f"IoU {_fmt(s2o, 'outer_iou', nd=3)}", _fmt(s2o, "outer_ssim", nd=4), ""]]
    if "before_stage4" in m:
        b4, bl = m["before_stage4"]["composite"], m["before_stage4"]["layers"]
        rows.insert(2, ["before stage 4 (stage 2 inner + stage 3 outer)", _fmt(b4, "psnr"), _fmt(b4, "psnr_masked"),
                        _fmt(b4, "ssim", nd=4), _fmt(b4, "ssim_masked", nd=4)])
        rows.insert(6, ["before stage 4: inner, garment-hidden region", "", _fmt(bl, "inner_psnr_hidden"), "",
                        _fmt(bl, "inner_ssim_hidden", nd=4)])
    rep.table(["", "PSNR (dB)", "PSNR masked / region", "SSIM", "SSIM masked / region"], rows)
    if "body_under_garment" in m:
        b, b1, o = m["body_under_garment"], m["body_under_garment_stage1_mesh"], m["outer_to_gt_garment"]
        rep.p("Body-under-garment surface error: GT inner-layer points under the GT garment → nearest point of the "
              "mesh (m).")
        rep.table(["mesh", "mean", "std", "max", "p99", "points"],
                  [["inner layer", *[_fmt(b, k, nd=4) for k in ("mean_m", "std_m", "max_m", "p99_m")],
                    b.get("points", "–")],
                   ["stage-1 mesh (one layer)", *[_fmt(b1, k, nd=4) for k in ("mean_m", "std_m", "max_m", "p99_m")],
                    b1.get("points", "–")]])
        rep.p(f"Outer surfels to the GT garment mesh: median {_fmt(o, 'median_m', ' m', nd=4)}, 99th percentile "
              f"{_fmt(o, 'p99_m', ' m', nd=4)}, {_fmt(o, 'within_0.02_m', ' %', 100, 1)} within 0.02 m.")
    rep.images(sorted((run / "layers").glob("inner_mesh_*.png")) + sorted((run / "layers").glob("layers_mesh_*.png")),
               run, ["inner-layer mesh (canonical)"] * 3 + ["inner (grey) and outer (green) meshes"] * 3, width=200)
    losses = [s for s in ("stage1", "stage2", "stage3", "stage4") if (run / s / "loss.png").is_file()]
    rep.images([run / s / "loss.png" for s in losses], run, [f"stage {s[-1]} loss" for s in losses], width=360)
    for r in layers.get("per_view", []):
        v = r["view"]
        rep.images([run / "eval" / f"{v}.png", run / "eval" / f"layers_{v}.png"], run,
                   [f"{v}: GT | composite | 4×|error|",
                    f"{v}: gt/body | inner | hidden region (red) | gt/garment | outer"], width=520)
    rep.write(run / "report.html")
