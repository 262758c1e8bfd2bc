"""``lgs-mi repose RUN --pose P ... -o OUT`` and ``lgs-mi tryon --body RUN_B --garment RUN_A ... -o OUT``: a
decomposed subject's layers in new poses, or wearing another subject's garment, scored against ground truth that
the scan generator makes for the same case.

Ground truth: the dataset's scene spec (``dataset.json`` ``spec``) built again by the generator in pose P — the
same garment definitions on the same body (repose), or body B's subject and inner garments with run A's outer
garment definition (try-on; its wrinkles take B's seed) — and rendered by Mitsuba like the dataset, with the
dataset's shading and samples, from ``views`` cameras of the dataset's test rig framed on the posed GT scan
(the held-out views' spacing: ``np.linspace`` over the 72 test cameras). Scores per pose: PSNR / SSIM over the
full image and inside the GT subject (alpha > 0.5), the silhouette IoU of the alphas, and the DINO similarity to
the GT render of the same camera when a DINOv2 folder is given (``dino_score``). The lights of a lit dataset are
fixed in the world, so a moved surface is shaded anew: the layers are relit by them (``mesh.relight``; the scores
above), and the colours as learnt are scored too, against the GT (``*_baked``) and against the GT with each surface
point lit as in the capture pose (``*_capture_light``), which leaves out the shading change they cannot follow. For
a try-on that GT is body B wearing A's garment in B's capture pose, while the garment's colours were learnt on A, so
it removes only part of the lighting change there; in a repose's capture pose, and for an albedo dataset, all three
are the plain scores. The same is computed in
the dataset's own pose (``capture``), which separates what meshing and binding cost from what the new pose costs.

```
OUT/<pose>/{inner,outer,composite}_posed.ply   posed surfels (2DGS layout + layer)
OUT/<pose>/{inner,outer}_mesh.ply              posed layer meshes (the garment after de-penetration)
OUT/<pose>/test_NNN.png                        GT | ours | 4×|error|
OUT/turntable.gif  OUT/walk.gif                the first pose from 24 azimuths; a walking cycle
OUT/<sequence>.gif                             a pose sequence given as a file holding a list of poses
OUT/metrics.json  OUT/report.html
```
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..mesh.deform import DepenetrationConfig

WHITE = (1.0, 1.0, 1.0)


def parse_pose(text: str):
    """A pose argument: a named pose, ``random-<seed>``, ``capture``, or a JSON / YAML file holding a pose dict
    (``lgs_mi.body.poses``) or a list of them (a sequence: animated, not scored). Returns (label, pose or list)."""
    from ..body import body_model
    from ..body.poses import pose_parameters
    p = Path(text)
    labels = body_model().bone_labels
    if p.suffix.lower() in (".json", ".yaml", ".yml"):
        if not p.is_file():
            raise ValueError(f"--pose {text}: file not found")
        import yaml

        from ..schema import yaml_load
        try:
            pose = yaml_load(p.read_text())
        except yaml.YAMLError as e:
            raise ValueError(f"{p}: not valid JSON / YAML ({e})") from None
        frames = pose if isinstance(pose, list) else [pose]
        if not frames:
            raise ValueError(f"{p}: an empty pose sequence")
        for i, f in enumerate(frames):
            try:
                pose_parameters(f, labels)
            except ValueError as e:
                raise ValueError(f"{p}" + (f" (frame {i})" if isinstance(pose, list) else "") + f": {e}") from None
        return p.stem, pose
    if text != "capture":
        pose_parameters(text, labels)
    return text, text


def _generated_meta(data: Path) -> dict:
    """``dataset.json`` of a generated dataset; refused without the scene spec and rig the ground truth needs."""
    meta_p = data / "dataset.json"
    meta = json.loads(meta_p.read_text()) if meta_p.is_file() else {}
    if "spec" not in meta or "rig" not in meta:
        raise ValueError(f"{meta_p}: no scene 'spec' / 'rig' (not a generated dataset), so there is no ground truth "
                         f"to score against")
    return meta


def _spec_of(run) -> dict | None:
    """The scene spec of a decomposition's generated dataset, read without loading its layers (None without one)."""
    p = Path(run) / "decompose.json"
    data = json.loads(p.read_text()).get("data") if p.is_file() else None
    meta = Path(data) / "dataset.json" if data else None
    return json.loads(meta.read_text()).get("spec") if meta is not None and meta.is_file() else None


def gt_scan(spec: dict, pose):
    """The generator's scan of a scene spec with the subject in ``pose``."""
    from ..scan.layered import build_scan
    s = json.loads(json.dumps(spec))
    s["subject"]["pose"] = pose
    return build_scan(s)


def tryon_spec(body_spec: dict, garment_spec: dict) -> dict:
    """Body B's subject and inner garments with A's outer garment (module docstring)."""
    from ..scan.garments import KINDS
    outer = lambda g: (g.get("layer", "outer") if g["kind"] == "makehuman" else KINDS[g["kind"]][0]) == "outer"
    worn = [g for g in garment_spec["garments"] if outer(g)]
    if not worn:
        raise ValueError(f"try-on: the garment run's scene {garment_spec.get('name')!r} has no outer garment")
    s = json.loads(json.dumps(body_spec))
    s["name"] = f"{body_spec['name']}_wearing_{garment_spec['name']}"
    s["garments"] = [g for g in body_spec["garments"] if not outer(g)] + worn
    from ..scan.layered import validate_spec
    return validate_spec(s, f"try-on {s['name']}")     # e.g. a MakeHuman suit over trousers is refused


def test_cameras(scan, rig: dict, views: int) -> list:
    from ..dataset.rig import RigConfig, framing, sphere_views
    r = dict(rig)
    r["elevations_deg"] = tuple(r["elevations_deg"])
    cams = sphere_views(*framing([m.vertices for m in scan.meshes()]), RigConfig(**r), "test")
    return [cams[i] for i in np.linspace(0, len(cams) - 1, min(views, len(cams))).astype(int)]


def render_gt(scan, cams, meta: dict, lit_in=None) -> list:
    """(rgb over white, alpha) per camera, as the dataset renders its views; ``lit_in``: the same subject in another
    pose, whose lighting each surface point carries (``GTScene.render``'s ``lit_as``; lit datasets only)."""
    from ..dataset.mitsuba_gt import GTScene
    from ..dataset.writer import rgba
    sc = GTScene(scan.combined_meshes())
    there = None if lit_in is None else GTScene(scan.combined_meshes(positions_from=lit_in))
    spp_side = int(round(np.sqrt(meta.get("spp", 9))))
    out = []
    for c in cams:
        im = rgba(sc.render(c, spp_side, meta.get("shading", "lit"), background=(0.0, 0.0, 0.0), lit_as=there))
        a = im[..., 3:]
        out.append((im[..., :3] * a + (1 - a), a))
    return out


def render_clouds(clouds, cams, K: int, centre) -> list:
    """(rgb over white, alpha) of posed clouds per camera: exact renders, the low-pass rule of each camera at
    ``centre``, as many rays per pixel as every score casts (``render.render_scored``)."""
    import drjit as dr

    from ..render import RenderOptions, render, render_scored
    from ..surfels import SurfelCloud
    cloud = SurfelCloud.concat(clouds)
    rule = RenderOptions()
    out = []
    with dr.suspend_grad():
        for c in cams:
            ell = rule.lowpass_floor(np.linalg.norm(c.center - centre), c.fx)
            out.append(render_scored(lambda cam: render(cloud, cam, RenderOptions(K=K, background=WHITE,
                                                                                    lowpass_extent=ell)), c))
    return out


def scores(pred, gt) -> dict:
    from ..metrics import psnr, ssim
    (p, pa), (g, ga) = pred, gt
    m = (ga > 0.5).astype(np.float64)
    a, b = pa[..., 0] > 0.5, ga[..., 0] > 0.5
    return {"psnr": psnr(p, g), "ssim": ssim(p, g), "psnr_masked": psnr(p, g, m), "ssim_masked": ssim(p, g, m),
            "iou": float((a & b).sum() / max((a | b).sum(), 1))}


def render_pose(layers, pose, spec: dict, meta: dict, views: int, dcfg: DepenetrationConfig, capture_scan) -> dict:
    """``layers`` posed and rendered from the test cameras with the generator's GT, as :func:`evaluate_pose` scores
    them: {'posed' (``LayerSet.posed``), 'gt_scan', 'cameras', and per camera (rgb over white, alpha): 'gt', 'carried'
    (the GT lit as in the capture pose), 'pred', 'baked' (the colours as learnt)}."""
    posed = layers.posed(pose, dcfg)
    gt = capture_scan if pose == "capture" else gt_scan(spec, pose)
    cams = test_cameras(gt, meta["rig"], views)
    gts = render_gt(gt, cams, meta)
    # the GT lit as in the capture pose (what a colour baked there carries): differs only for a moved, lit subject
    carried = gts if pose == "capture" or meta.get("shading", "lit") != "lit" else \
        render_gt(gt, cams, meta, lit_in=capture_scan)
    centre = np.concatenate([m.vertices for m in gt.meshes()]).mean(0)
    preds = render_clouds([posed["inner"], posed["outer"]], cams, layers.K, centre)
    baked = preds if "baked" not in posed else \
        render_clouds([posed["baked"]["inner"], posed["baked"]["outer"]], cams, layers.K, centre)
    return {"posed": posed, "gt_scan": gt, "cameras": cams, "gt": gts, "carried": carried, "pred": preds,
            "baked": baked}


def evaluate_pose(layers, label: str, pose, spec: dict, meta: dict, views: int, out: Path,
                  dcfg: DepenetrationConfig, capture_scan, dino: str = "") -> tuple:
    """Pose ``layers``, write its PLYs, meshes and comparison images under ``out/label``; (the scores, the posed
    layers). ``capture_scan``: the generator's scan in the capture pose."""
    import trimesh

    from ..dino_score import dino_similarity
    from ..report import save_png
    from ..surfels import SurfelCloud
    t0 = time.perf_counter()
    d = out / label
    d.mkdir(parents=True, exist_ok=True)
    r = render_pose(layers, pose, spec, meta, views, dcfg, capture_scan)
    posed, gt, cams = r["posed"], r["gt_scan"], r["cameras"]
    gts, carried, preds, baked = r["gt"], r["carried"], r["pred"], r["baked"]
    for n in ("inner", "outer"):
        posed[n].save_ply(d / f"{n}_posed.ply")
        trimesh.Trimesh(*posed[f"{n}_mesh"], process=False).export(d / f"{n}_mesh.ply")
    SurfelCloud.concat([posed["inner"], posed["outer"]]).save_ply(d / "composite_posed.ply")
    rows = []
    for c, p, b, g, gc in zip(cams, preds, baked, gts, carried):
        sb, sc = scores(b, g), scores(b, gc)
        rows.append({"view": c.name, **scores(p, g), "psnr_masked_baked": sb["psnr_masked"],
                     "ssim_masked_baked": sb["ssim_masked"], "psnr_masked_capture_light": sc["psnr_masked"],
                     "ssim_masked_capture_light": sc["ssim_masked"]})
        save_png(d / f"{c.name}.png", np.concatenate([g[0], p[0], 4 * np.abs(g[0] - p[0])], 1))
    mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k != "view"}
    dino_s = dino_similarity([p[0] for p in preds], [g[0] for g in gts], dino)
    return {"pose": label, "views": len(rows), "mean": mean, "dino_similarity": dino_s, "per_view": rows,
            "relit": "baked" in posed, "light_ratio": posed.get("light_ratio"), "penetration": posed["penetration"],
            "gt_penetration": {k: v for k, v in gt.checks.items() if "penetration" in k},
            "images": [f"{label}/{c.name}.png" for c in cams], "seconds": time.perf_counter() - t0}, posed


def turntable(layers, posed: dict, path: Path, frames: int = 24, res: int = 160) -> None:
    """``posed`` layers (``LayerSet.posed``) from ``frames`` azimuths around them, as an animated GIF."""
    import imageio.v2 as imageio

    from ..render.camera import Camera
    from ..dataset.rig import framing
    c, r = framing([posed["inner_mesh"][0], posed["outer_mesh"][0]])
    dist = 1.1 * r / np.sin(np.radians(20))
    cams = []
    for i in range(frames):
        az = 2 * np.pi * i / frames
        eye = c + dist * np.array([np.cos(0.15) * np.sin(az), -np.cos(0.15) * np.cos(az), np.sin(0.15)])
        cams.append(Camera.look_at(eye, c, width=res, height=res, fov_y_deg=40))
    imgs = render_clouds([posed["inner"], posed["outer"]], cams, layers.K, c)
    imageio.mimsave(path, [(255 * im).astype(np.uint8) for im, _ in imgs], duration=0.12, loop=0)


def sequence(layers, poses, path: Path, res: int = 160, dcfg=DepenetrationConfig()) -> dict:
    """An animated GIF of the layers through ``poses`` from the front-left (the camera framed on the first pose);
    returns the garment vertices left inside the body per frame."""
    import imageio.v2 as imageio

    from ..render.camera import Camera
    ims, inside = [], []
    cam, c = None, None
    for pose in poses:
        posed = layers.posed(pose, dcfg)
        inside.append(posed["penetration"]["inside_after"])
        if cam is None:
            v = posed["inner_mesh"][0]
            c = 0.5 * (v.min(0) + v.max(0))
            r = 0.5 * float(np.ptp(v[:, 2]))
            cam = Camera.look_at(c + 1.15 * r / np.sin(np.radians(20)) * np.array([0.5, -0.85, 0.15]), c,
                                 width=res, height=res, fov_y_deg=40)
        ims.append(render_clouds([posed["inner"], posed["outer"]], [cam], layers.K, c)[0][0])
    imageio.mimsave(path, [(255 * im).astype(np.uint8) for im in ims], duration=0.1, loop=0)
    return {"frames": len(ims), "inside_after_per_frame": inside}


def run_poses(layers, poses, spec: dict, meta: dict, out: Path, views: int = 6, gifs: bool = True,
              title: str = "", baseline: dict | None = None, progress=print, dino: str = "") -> dict:
    """Score ``layers`` in the capture pose and in every (label, pose), write the GIFs and the report."""
    from ..report import write_json
    out.mkdir(parents=True, exist_ok=True)
    dcfg = DepenetrationConfig()
    results, posed = [], []
    from ..body.poses import walk_cycle
    single = [p for p in poses if not isinstance(p[1], list) and p[0] != "capture"]
    capture_scan = gt_scan(spec, layers.capture_pose)
    for label, pose in [("capture", "capture")] + single:
        progress(f"  {label}: pose, de-penetrate, render, ground truth")
        r, p = evaluate_pose(layers, label, pose, spec, meta, views, out, dcfg, capture_scan, dino)
        results.append(r)
        posed.append(p)
    metrics = {"subject": layers.name, "relit": layers.capture_light is not None, "poses": results,
               "transfer": layers.transfer, "baseline": baseline or {}, "sequences": {}}
    for label, seq in [p for p in poses if isinstance(p[1], list)]:
        progress(f"  sequence {label}: {len(seq)} frames")
        metrics["sequences"][label] = sequence(layers, seq, out / f"{label}.gif", dcfg=dcfg)
    if gifs:
        progress("  turntable and walking cycle")
        turntable(layers, posed[1 if single else 0], out / "turntable.gif")   # the first pose asked for
        metrics["walk"] = sequence(layers, walk_cycle(12), out / "walk.gif", dcfg=dcfg)
    write_json(out / "metrics.json", metrics)
    _report(out, title or f"lgs-mi: {layers.name}", metrics, gifs)
    return metrics


def run_repose(run_dir, poses, out_dir, views: int = 6, gifs: bool = True, progress=print, dino: str = "",
               relight: bool = True) -> dict:
    from .animate import LayerSet
    run, out = Path(run_dir), Path(out_dir)
    layers = LayerSet.from_run(run, relight)
    meta = _generated_meta(layers.data_dir)
    m = json.loads((run / "metrics.json").read_text()) if (run / "metrics.json").is_file() else {}
    # a run scored before held-out views cast several rays per pixel has no 'rays_per_side': one ray
    base = {"heldout_capture_pose": m.get("composite", {}), "heldout_rays_per_side": m.get("rays_per_side", 1)}
    return run_poses(layers, poses, meta["spec"], meta, out, views, gifs, f"lgs-mi repose: {run.name}", base,
                     progress, dino)


def run_tryon(body_run, garment_run, poses, out_dir, views: int = 6, gifs: bool = True, progress=print,
              dino: str = "", relight: bool = True) -> dict:
    from .animate import LayerSet
    specs = [_spec_of(r) for r in (body_run, garment_run)]
    if None not in specs:
        tryon_spec(*specs)          # a pair the generator cannot dress is refused before the layers load
    body, garment = LayerSet.from_run(body_run, relight), LayerSet.from_run(garment_run, relight)
    mb, mg = _generated_meta(body.data_dir), _generated_meta(garment.data_dir)
    progress(f"  transferring {garment.name}'s garment onto {body.name}")
    dressed = body.wearing(garment)
    return run_poses(dressed, poses, tryon_spec(mb["spec"], mg["spec"]), mb, Path(out_dir), views, gifs,
                     f"lgs-mi tryon: {garment.name}'s garment on {body.name}", None, progress, dino)


def _report(out: Path, title: str, m: dict, gifs: bool) -> None:
    from ..report import HtmlReport
    rep = HtmlReport(title)
    b = (m.get("baseline") or {}).get("heldout_capture_pose", {})
    if b:
        from ..render import SCORED_RAYS_PER_SIDE as n
        rays = m["baseline"]["heldout_rays_per_side"]
        rep.p(f"The decomposition's own held-out score in the capture pose (surfels posed directly, no meshes): "
              f"masked PSNR {b.get('psnr_masked', float('nan')):.2f} dB, PSNR {b.get('psnr', float('nan')):.2f} dB"
              + ("." if rays == n else f", scored with {rays}² rays per pixel where the poses below cast {n}²: "
                 f"not comparable."))
    if m.get("transfer"):
        t = m["transfer"]
        rep.p(f"Garment from {t['garment_from']}: moved by the canonical bodies' displacement; "
              f"{t['canonical_inside_before']} garment vertices inside the new body before de-penetration, "
              f"{t['canonical_inside_after']} after.")
    rows = []
    for r in m["poses"]:
        s, pen = r["mean"], r["penetration"]
        dn = r["dino_similarity"]
        rows.append([r["pose"], f"{s['psnr']:.2f}", f"{s['psnr_masked']:.2f}", f"{s['ssim_masked']:.4f}",
                     f"{s['psnr_masked_baked']:.2f}", f"{s['psnr_masked_capture_light']:.2f}", f"{s['iou']:.3f}", f"{dn:.3f}" if isinstance(dn, float) else dn, pen["inside_before"], pen["inside_after_laplacian"], pen["inside_after"],
                     pen["body_self_overlap_vertices"], f"{1000 * pen['mean_displacement_m']:.1f}"])
    rep.table(["pose", "PSNR", "PSNR masked", "SSIM masked", "PSNR masked, colours as learnt",
               "the same against the GT in the capture pose's light",
               "silhouette IoU", "DINO similarity", "garment vertices inside: after LBS",
               "after Laplacian", "after projection", "inner-mesh vertices inside itself", "mean garment move (mm)"], rows)
    rep.p("The dataset's lights are fixed in the world, so a moved surface is shaded anew in the ground truth. "
          + ("The layers are relit by them: each surfel's colour, in linear RGB, times its irradiance on the "
             "posed layer meshes over its irradiance where the colour was learnt. " if m.get("relit") else
             "The layers are not relit (an albedo dataset, or --no-relight). ")
          + "The columns on the colours as learnt score them unrelit, against the ground truth and against the "
          "ground truth with each surface point lit where it was in the capture pose (the same triangle and "
          "barycentrics), which leaves out that shading change.")
    rep.p("Garment vertices left inside the body sit where the posed inner-layer mesh overlaps itself (skinning folds "
          "at raised shoulders or a bent hip): there no short move leads out of both sheets.")
    if gifs:
        rep.images([out / "turntable.gif", out / "walk.gif"], out, ["turntable", "walking cycle"], width=240)
    for label, sq in m.get("sequences", {}).items():
        rep.images([out / f"{label}.gif"], out, [f"{label}: {sq['frames']} frames, garment vertices left inside "
                                                  f"the body per frame {sq['inside_after_per_frame']}"], width=240)
    for r in m["poses"]:
        rep.images([out / p for p in r["images"][:3]], out, [f"{r['pose']}: GT | ours | 4×|error|"] * 3, width=360)
    rep.write(out / "report.html")
