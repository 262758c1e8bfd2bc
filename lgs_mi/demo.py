"""``lgs-mi demo``: what the toolkit can do today, on the built-in scene, with a report.

1. the renderer cross-check (``lgs-mi validate renderer``) over every scene family;
2. renders of the built-in two-layer humanoid from a ring of cameras: rgb, depth, normals, layer labels, the body
   layer alone, and the ray statistics of each view;
3. a renderer smoke fit: a copy of the subject with perturbed colours, opacities and positions is fitted back to
   target views with Adam through the renderer's gradients (proxies rebuilt as the surfels move), with the loss
   and PSNR curve. (The stage trainer with densification comes with the stage-1 issue.)
4. a layered scan (Anny body + garments) of a scene spec rendered into a dataset by Mitsuba, checked, with its
   contact sheet;
5. stage 1 on that dataset (quick preset), evaluated on the held-out test views;
6. the mesh of stage 1 (TSDF), the garment vote and the coarse garment layer, evaluated against the GT scan;
   stages 2 to 4, the layers, evaluated against the GT layer renders;
7. the layers bound to their meshes and reposed (``lgs-mi repose``: arms raised, seated), scored against the
   generator's re-posed scan, with a turntable and a walking-cycle GIF; with ``--tryon``, a second subject
   decomposed at a small resolution and dressed in the first one's garment.
The report opens with the overview strip and the headline scores (``_glance``).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import backend
from .outputs import check_target, mark, remove_own
from .schema import merge, ranged, read_yaml

REPO_SCENE = Path(__file__).resolve().parents[1] / "scenes" / "demo.yaml"


@dataclass
class DemoConfig:
    subject: str = ranged("humanoid", choices=("humanoid",))
    surfels: int = ranged(30000, lo=100)
    garment_fraction: float = ranged(0.3, hi=1.0, hi_open=True)
    views: int = ranged(4, lo=1)
    resolution: int = ranged(256, lo=16, hi=4096)
    camera_distance: float = ranged(2.2, lo=0.0, lo_open=True)
    fov_y_deg: float = ranged(50.0, lo=5.0, hi=120.0)
    K: int = ranged(32, lo=1, hi=1024)
    validation_seeds: int = ranged(3, lo=1)
    fit_surfels: int = ranged(6000, lo=100)
    fit_views: int = ranged(4, lo=1)
    fit_resolution: int = ranged(128, lo=16, hi=4096)
    fit_iterations: int = ranged(60, lo=1)
    dataset_scene: str = "male_tshirt_trousers"  # a scenes/*.yaml name rendered as a dataset (empty: skip)
    dataset_resolution: int = ranged(128, lo=16, hi=4096)
    decompose_preset: str = ranged("quick", choices=("", "quick", "default", "paper"))  # the decomposition of
    #                                   that dataset ('' skips it): stage 1, mesh, stages 2, 3, 4
    decompose_set: list = field(default_factory=list)   # stageN.KEY=VALUE overrides (lgs-mi decompose --set)
    mesh_resolution: int = ranged(192, lo=32, hi=1024)
    repose: list = field(default_factory=lambda: ["arms_raised", "seated_bend"])  # poses of step 7 ([] skips it)
    tryon: bool = False                 # then decompose tryon_scene and dress it in the first subject's garment
    tryon_scene: str = "female_longsleeve_shorts"
    tryon_resolution: int = ranged(64, lo=16, hi=4096)

    @classmethod
    def from_yaml(cls, path) -> "DemoConfig":
        path = Path(path)
        cfg = merge(cls(), read_yaml(path, "a mapping of DemoConfig fields"), str(path))
        for key in ("dataset_scene", "tryon_scene"):
            name = getattr(cfg, key)
            if name and not (REPO_SCENE.parent / f"{name}.yaml").is_file():
                known = sorted(q.stem for q in REPO_SCENE.parent.glob("*.yaml") if q.stem != "demo")
                raise ValueError(f"{path}: {key}: no scene {name!r} in scenes/; known: {known}")
        cfg.decompose_config()          # its --set values, checked now rather than after the first steps
        from .pipeline.repose import parse_pose
        for p in cfg.repose:
            parse_pose(p)
        return cfg

    def decompose_config(self):
        from .pipeline.decompose import decompose_config
        return decompose_config(self.decompose_preset, list(self.decompose_set) + [f"mesh_resolution={self.mesh_resolution}"])

    def quick(self) -> "DemoConfig":
        return DemoConfig(**{**asdict(self), "surfels": min(self.surfels, 10000), "resolution": 128,
                             "validation_seeds": 1, "fit_surfels": 3000, "fit_resolution": 96,
                             "fit_iterations": 25, "dataset_scene": "tiny", "dataset_resolution": 64,
                             "tryon_scene": "tiny_female", "tryon_resolution": 64,
                             "decompose_set": ["stage1.iterations=150", "stage1.eval_every=150",
                                               "stage1.checkpoint_every=150", "stage1.lr.sh=0.02",
                                               "stage1.guidance.start=75"]
                             + [f"{s}.{k}" for s in ("stage2", "stage3") for k in
                                ("iterations=100", "eval_every=100", "checkpoint_every=100", "surfels=3000",
                                 "lr.sh=0.02", "guidance.start=25", "loss.distortion_from=50",
                                 "loss.normal_from=60")] + ["stage3.prune_every=50", "stage3.prune_from=50"]
                             + ["stage4.iterations=30", "stage4.eval_every=30", "stage4.checkpoint_every=30",
                                "stage4.lr.sh=0.02"],
                             "mesh_resolution": 128})


def ring_cameras(count, distance, resolution, fov, height=1.0, look_z=0.95, phase=0.0):
    from .render import Camera
    cams = []
    for i in range(count):
        az = phase + 2 * np.pi * i / count
        eye = [distance * np.sin(az), -distance * np.cos(az), height]
        cams.append(Camera.look_at(eye, [0, 0, look_z], width=resolution, height=resolution, fov_y_deg=fov,
                                   name=f"view_{i:02d}"))
    return cams


def _glance(summary: dict, out: Path):
    """The report's first section: the overview strip (``lgs_mi.overview``, of this run's own steps) and the
    headline numbers of the run (a score the run has no ground truth for is left out)."""
    from .overview import draw_overview
    from .report import HtmlReport
    top = HtmlReport("")
    top.h2("At a glance")
    poses = [p for p in summary.get("repose", {}) if p != "capture"]
    if "decompose" in summary:
        drawn = draw_overview(out, out / "overview.png", pose=poses[0] if poses else None,
                              tryon="tryon" in summary)
        if drawn is not None:
            top.images([drawn[0]], out, [drawn[1]], width=820)
    xc, fit = summary["validation"], summary["fit"]
    rows = [["overall", f"{'PASS' if summary['pass'] else 'FAIL'} in {summary['elapsed_s'] / 60:.1f} min"],
            ["renderer cross-check", f"{'PASS' if xc['pass'] else 'FAIL'} in {xc['elapsed_s']:.0f} s"],
            ["smoke fit, PSNR", f"{fit['psnr'][0]:.1f} → {fit['psnr'][-1]:.1f} dB"]]
    if "decompose" in summary:
        d, lay = summary["decompose"], summary["decompose"].get("layers", {})
        body = d.get("body_under_garment") or {}
        for label, value, fmt in (
                ("stage 1, held-out masked PSNR", summary["stage1"]["final"].get("psnr_masked"), "{:.2f} dB"),
                ("inner + outer recomposed, held-out masked PSNR", d["composite"].get("psnr_masked"), "{:.2f} dB"),
                ("inner layer where the garment hid it, PSNR", lay.get("inner_psnr_hidden"), "{:.2f} dB"),
                ("outer layer against the GT garment, IoU", lay.get("outer_iou"), "{:.3f}"),
                ("body under the garment against the GT, mean",
                 None if body.get("mean_m") is None else 1e3 * body["mean_m"], "{:.1f} mm")):
            if value is not None:
                rows.append([label, fmt.format(value)])
    for pose, r in summary.get("repose", {}).items():
        rows.append([f"reposed, {pose}: masked PSNR; garment vertices inside the body",
                     f"{r['psnr_masked']:.2f} dB; {r['garment_vertices_inside_after']}"])
    for pose, r in summary.get("tryon", {}).items():
        rows.append([f"tried on, {pose}: masked PSNR; silhouette IoU", f"{r['psnr_masked']:.2f} dB; {r['iou']:.3f}"])
    top.table(["", "this run"], rows)
    top.p("The scores are against the generator's ground truth (its scans and their Mitsuba renders); the sections "
          "below hold the pictures, the conditions and the details.")
    return top


def run_demo(out_dir, cfg: DemoConfig, progress=print) -> dict:
    import drjit as dr
    import mitsuba as mi

    from lgs_mi_validation import crosscheck

    from .render import RenderOptions, render
    from .report import HtmlReport, output_images, save_png, write_json
    from .shapes import humanoid

    out = Path(out_dir)
    check_target(out, "demo", force=False, same=True)   # an earlier demo's folder is rewritten, nothing else
    mark(out, "demo")
    t_start = time.perf_counter()
    variant = backend.init()
    llvm = ".".join(map(str, dr.detail.llvm_version())) if variant.startswith("llvm") else "n/a"
    rep = HtmlReport("lgs-mi demo")
    rep.p(f"variant {variant}, LLVM {llvm}, Mitsuba {mi.__version__}, Dr.Jit {dr.__version__}")
    summary = {"config": asdict(cfg), "variant": variant, "llvm": llvm}
    steps = {}

    def lap(name):          # wall seconds of each step since the one before (summary's step_seconds)
        steps[name] = time.perf_counter() - t_start - sum(steps.values())

    # 1. cross-check
    xc_progress = progress
    progress = progress or (lambda *a: None)
    progress("[1/7] renderer cross-check (Dr.Jit vs torch reference vs finite differences)")
    xc = crosscheck.run(None, seeds=tuple(range(cfg.validation_seeds)), progress=xc_progress)
    table = crosscheck.format_table(xc)
    progress(table)
    crosscheck.write_json(xc, out / "validation_renderer.json")
    rep.h2("Renderer cross-check")
    rep.p("Per output: the forward error relative to the reference's largest value, the gradient of a random linear "
          "functional of that output for each parameter group against the torch reference's autograd (float64) and "
          "against central finite differences, the densification statistics; the reference builds its own camera, "
          "constants and low-pass floor. Margin = worst error / tolerance over seeds (> 1 fails).")
    rep.pre(table)
    summary["validation"] = {"pass": xc["pass"], "elapsed_s": xc["elapsed_s"],
                             "families": {k: {"margins": v["margins"], "pass": v["pass"]}
                                          for k, v in xc["families"].items()}}
    lap("cross_check")

    # 2. showcase renders
    progress(f"[2/7] rendering the built-in humanoid ({cfg.surfels} surfels, {cfg.views} views, {cfg.resolution}²)")
    body, garment = humanoid(cfg.surfels, garment_fraction=cfg.garment_fraction)
    body.save_ply(out / "humanoid_body.ply")
    garment.save_ply(out / "humanoid_garment.ply")
    opts = RenderOptions(K=cfg.K, background=(1.0, 1.0, 1.0))
    cams = ring_cameras(cfg.views, cfg.camera_distance, cfg.resolution, cfg.fov_y_deg, phase=0.3)
    rep.h2("Built-in two-layer humanoid")
    rep.p(f"{len(body)} body surfels (layer 0) + {len(garment)} garment surfels (layer 1), rendered together. "
          "Columns: rgb, expected depth, normals, layer labels (red body, green garment), body layer alone.")
    rows = []
    view_stats = []
    for cam in cams:
        t0 = time.perf_counter()
        o = render([body, garment], cam, opts)
        dr.eval(o.rgb.array)
        dt = time.perf_counter() - t0
        paths = output_images(o, out / "views" / cam.name)
        ob = render(body, cam, RenderOptions(K=cfg.K, background=(1.0, 1.0, 1.0), num_labels=2))
        pb = out / "views" / f"{cam.name}_body_only.png"
        save_png(pb, ob.numpy("rgb"))
        rep.images([paths["rgb"], paths["depth"], paths["normal"], paths["labels"], pb], out,
                   [f"{cam.name} rgb", "depth", "normal", "labels", "body layer alone"], width=180)
        st = o.stats
        rows.append([cam.name, f"{1e3 * dt:.0f}", st["rays_hit"], f"{st['hits_per_hit_ray']:.1f}", st["max_hits"],
                     f"{st['saturated_rays'] / max(st['rays_hit'], 1):.3f}", f"{st['residual_T_mean']:.4f}",
                     f"{st['casts_per_ray']:.2f}", "yes" if st["proxy_built"] else "cached"])
        view_stats.append({"camera": cam.name, "render_ms": 1e3 * dt, **st})
    rep.table(["view", "render ms", "rays hit", "hits / hit ray", "max hits", "saturated / hit rays",
               "mean residual T", "casts / ray", "proxy build"], rows)
    summary["views"] = view_stats
    lap("showcase")

    # 3. smoke fit
    progress(f"[3/7] renderer smoke fit ({cfg.fit_surfels} surfels, {cfg.fit_views} views, "
             f"{cfg.fit_iterations} iterations)")
    fit = smoke_fit(cfg, out)
    rep.h2("Renderer smoke fit")
    rep.p("Targets: the humanoid rendered from a ring of views. Start: the same surfels with colours replaced by "
          "noise, opacities lowered to 0.5 and centres jittered by 4 mm. Adam on every parameter group through the "
          "renderer's gradients; proxies are rebuilt whenever the surfels moved. PSNR is over all pixels of the "
          "training views.")
    rep.images([out / "fit" / "curve.png", out / "fit" / "start.png", out / "fit" / "end.png",
                out / "fit" / "target.png"], out, ["loss and PSNR", "start", "after fit", "target"], width=220)
    rep.table(["PSNR start (dB)", "PSNR end (dB)", "iterations", "s / iteration", "proxy builds"],
              [[f"{fit['psnr'][0]:.2f}", f"{fit['psnr'][-1]:.2f}", len(fit["psnr"]) - 1,
                f"{fit['seconds_per_iteration']:.2f}", fit["proxy_builds"]]])
    summary["fit"] = fit
    lap("smoke_fit")
    ds_ok = True
    if cfg.dataset_scene:
        from .dataset.check import check_dataset
        progress(f"[4/7] layered scan and Mitsuba dataset of scenes/{cfg.dataset_scene}.yaml "
                 "(the first run builds the body model's cache, ~1.5 min)")
        scan, meta = scene_dataset(cfg.dataset_scene, cfg.dataset_resolution, out / "dataset")
        chk = check_dataset(out / "dataset")
        ds_ok = chk["ok"]
        rep.h2(f"Dataset of scenes/{cfg.dataset_scene}.yaml")
        rep.p(f"Anny body, {len(scan.garments)} garments ({', '.join(g.name for g in scan.garments)}), rendered by "
              f"Mitsuba: {meta['views']['train']} training + {meta['views']['test']} test views; checks "
              f"{scan.checks}; dataset check {'OK' if ds_ok else 'FAILED: ' + '; '.join(chk['problems'])} "
              f"(camera convention: {chk['convention_check']['fraction']:.4f} of visible GT face centres on their "
              "own label). Rows: views, label masks (body, outer garment, inner garment).")
        rep.images([out / "dataset" / "contact_sheet.png"], out, ["contact sheet"], width=600)
        summary["dataset"] = {"scene": cfg.dataset_scene, "views": meta["views"], "checks": scan.checks,
                              "check_ok": ds_ok, "convention_fraction": chk["convention_check"]["fraction"]}
        lap("dataset")
        if cfg.decompose_preset and ds_ok:
            summary["stage1"], summary["mesh"], summary["decompose"] = _demo_decompose(cfg, out, rep, progress)
            lap("decompose")
            if cfg.repose:
                summary["repose"] = _demo_repose(cfg, out, rep, progress)
                lap("repose")
            if cfg.tryon:
                summary["tryon"] = _demo_tryon(cfg, out, rep, progress)
                lap("tryon")
    summary["elapsed_s"] = time.perf_counter() - t_start
    summary["step_seconds"] = steps
    rep.h2("Where the time went")
    rep.table(["step"] + list(steps), [["wall seconds"] + [f"{v:.0f}" for v in steps.values()]])
    summary["pass"] = bool(xc["pass"] and fit["psnr"][-1] > fit["psnr"][0] + 3.0 and ds_ok)
    rep.p(f"Total {summary['elapsed_s']:.0f} s. Overall: {'PASS' if summary['pass'] else 'FAIL'}.")
    rep.insert(1, _glance(summary, out))
    rep.write(out / "report.html")
    write_json(out / "summary.json", summary)
    return summary


def _demo_decompose(cfg, out: Path, rep, progress):
    import json
    from .pipeline.decompose import run_decompose
    run = out / "decompose"
    remove_own(run, "decomposition")      # the demo's own output of an earlier demo run
    dc = cfg.decompose_config()
    s4 = dc.stage4.iterations if dc.stage4.enabled else "off"
    progress(f"[5/7] decomposition ({cfg.decompose_preset} preset): stage 1 ({dc.stage1.iterations} iterations, "
             f"{dc.stage1.surfels} surfels), mesh + garment vote, stage 2 ({dc.stage2.iterations}), stage 3 "
             f"({dc.stage3.iterations}), stage 4 ({s4})")
    md = run_decompose(out / "dataset", run, dc, progress=lambda *a: None, bars=False)
    s1 = run / "stage1"
    m = json.loads((s1 / "metrics.json").read_text())
    mm = json.loads((s1 / "mesh" / "mesh_metrics.json").read_text())
    f = m["final"]["mean"]
    rep.h2("Stage 1: one surfel layer in canonical space")
    rep.p(f"{cfg.decompose_preset} preset, {m['iterations']} iterations in {m['seconds']:.0f} s, {m['surfels']} "
          f"surfels. Held-out test views: PSNR {f['psnr']:.2f} dB (inside the subject mask {f['psnr_masked']:.2f} "
          f"dB), SSIM {f['ssim']:.4f} (masked {f['ssim_masked']:.4f}). Panels: ground truth | render | 4×|error|.")
    rep.images([s1 / "loss.png"], out, ["loss and held-out masked PSNR"], width=420)
    g = m["grid_posing_error"]
    rep.p(f"Canonical pose (blue; front and side) beside the observed pose (grey). The canonical body's vertices "
          f"posed through the skinning grid land {g['mean_mm']:.2f} mm (mean) / {g['max_mm']:.2f} mm (max) from the "
          f"observed body mesh.")
    rep.images([s1 / "canonical.png"], out, ["canonical | observed"], width=800)
    evs = sorted((s1 / "eval").glob("*.png"))[:4]
    rep.images(evs, out, [p.stem for p in evs], width=400)
    pics = _mesh_pictures(s1 / "mesh")
    rep.h2("Mesh and garment extraction")
    rep.table(["Chamfer (mm)", "F@5mm", "F@10mm", "normal error (°)", "garment IoU", "garment surfels",
               "inner surfels"], [[mm.get("chamfer_mm", float("nan")), mm.get("fscore_5mm", float("nan")),
                                   mm.get("fscore_10mm", float("nan")), mm.get("normal_error_deg", float("nan")),
                                   mm.get("garment_iou", float("nan")), mm["garment_surfels"], mm["inner_surfels"]]])
    rep.images(pics, out, ["posed mesh (grey) with voted garment faces (green)"] * len(pics), width=240)
    progress("[6/7] layers: inner and outer against the GT layer renders and meshes")
    c, L = md["composite"], md["layers"]
    rep.h2("Decomposition: inner and outer layer")
    secs = sum(md["stage_seconds"].get(s, 0) for s in ("stage2", "stage3", "stage4"))
    before = md.get("before_stage4", {}).get("composite", {}).get("psnr_masked")
    rep.p(f"Stage 2 ({dc.stage2.iterations} iterations), stage 3 ({dc.stage3.iterations}) and stage 4 "
          f"({s4}) in {secs:.0f} s. Recomposition masked PSNR "
          f"{c['psnr_masked']:.2f} dB (stage 1 alone {f['psnr_masked']:.2f}"
          + (f", before stage 4 {before:.2f}" if before is not None else "") + "); inner layer alone vs "
          f"gt/body in the garment-hidden region {L.get('inner_psnr_hidden', float('nan')):.2f} dB (stage-1 coarse "
          f"inner {md['stage1_coarse_inner'].get('inner_psnr_hidden', float('nan')):.2f}); outer alone vs "
          f"gt/garment IoU {L.get('outer_iou', float('nan')):.3f}. Full report: decompose/report.html.")
    shots = sorted((run / "eval").glob("layers_*.png"))[:3]
    rep.images(shots, out, ["gt/body | inner | hidden region (red) | gt/garment | outer"] * len(shots), width=600)
    return ({"final": f, "iterations": m["iterations"], "seconds": m["seconds"], "surfels": m["surfels"]}, mm,
            {"composite": c, "layers": L, "stage_seconds": md["stage_seconds"],
             "body_under_garment": md.get("body_under_garment", {})})


def _demo_repose(cfg, out: Path, rep, progress) -> dict:
    from .pipeline.repose import parse_pose, run_repose
    progress(f"[7/7] repose: the layers bound to their meshes in {', '.join(cfg.repose)} and a walking cycle")
    m = run_repose(out / "decompose", [parse_pose(p) for p in cfg.repose], out / "repose", views=6,
                   progress=lambda *a: None)
    rep.h2("Reposing: layer meshes with their surfels bound, LBS, Laplacian de-penetration")
    rows = []
    for r in m["poses"]:
        s, pen = r["mean"], r["penetration"]
        rows.append([r["pose"], f"{s['psnr_masked']:.2f}", f"{s['psnr_masked_baked']:.2f}",
                     f"{s['psnr_masked_capture_light']:.2f}", f"{s['iou']:.3f}", pen["inside_before"], pen["inside_after"]])
    rep.p("Against the generator's scan in the same pose, 6 test-rig views each ('capture': the dataset's own pose, "
          "through the meshes); " + ("the layers relit by the dataset's lights" if m["relit"] else "not relit")
          + ". Full report: repose/report.html.")
    rep.table(["pose", "PSNR masked (dB)", "colours as learnt", "colours as learnt, GT in the capture pose's light",
               "silhouette IoU",
               "garment vertices inside the body: after LBS",
               "after de-penetration"], rows)
    rep.images([out / "repose" / "turntable.gif", out / "repose" / "walk.gif"], out, ["turntable", "walking cycle"],
               width=240)
    shots = [out / "repose" / r["images"][0] for r in m["poses"]]
    rep.images(shots, out, [f"{r['pose']}: GT | ours | 4×|error|" for r in m["poses"]], width=420)
    return {r["pose"]: {**{k: r["mean"][k] for k in ("psnr", "psnr_masked", "ssim_masked", "iou", "psnr_masked_baked",
                                                      "psnr_masked_capture_light")}, "relit": r["relit"],
                        "garment_vertices_inside_before": r["penetration"]["inside_before"],
                        "garment_vertices_inside_after": r["penetration"]["inside_after"]} for r in m["poses"]}


def scene_dataset(scene: str, resolution: int, dest: Path):
    """(scan, dataset meta) of ``scenes/<scene>.yaml`` rendered into ``dest`` at ``resolution`` (the demo's own
    folder: replaced)."""
    from .dataset.rig import rig_from_spec
    from .dataset.writer import write_dataset
    from .scan.layered import build_scan, load_spec
    spec = load_spec(REPO_SCENE.parent / f"{scene}.yaml")
    scan = build_scan(spec)
    return scan, write_dataset(scan, dest, rig_from_spec(spec, resolution or None), force=True, progress=False)


def _demo_tryon(cfg, out: Path, rep, progress) -> dict:
    from .pipeline.decompose import run_decompose
    from .pipeline.repose import parse_pose, run_tryon
    progress(f"[try-on] scenes/{cfg.tryon_scene}.yaml at {cfg.tryon_resolution}², decomposed, dressed in the first "
             f"subject's garment")
    scene_dataset(cfg.tryon_scene, cfg.tryon_resolution, out / "tryon_dataset")
    run = out / "tryon_decompose"
    remove_own(run, "decomposition")      # the demo's own output of an earlier demo run
    run_decompose(out / "tryon_dataset", run, cfg.decompose_config(), progress=lambda *a: None, bars=False)
    m = run_tryon(run, out / "decompose", [parse_pose(p) for p in cfg.repose], out / "tryon", views=6,
                  progress=lambda *a: None)
    rep.h2(f"Try-on: the garment of scenes/{cfg.dataset_scene}.yaml on scenes/{cfg.tryon_scene}.yaml")
    t = m["transfer"]
    rep.p(f"Garment carried by the canonical bodies' displacement: {t['canonical_inside_before']} garment vertices "
          f"inside the new body's inner layer before de-penetration, {t['canonical_inside_after']} after. Scored "
          f"against the generator's scan of that body in that garment; "
          + ("the layers relit by the dataset's lights" if m["relit"] else "not relit")
          + ". Full report: tryon/report.html.")
    rep.table(["pose", "PSNR masked (dB)", "colours as learnt", "silhouette IoU",
               "garment vertices inside after de-penetration"],
              [[r["pose"], f"{r['mean']['psnr_masked']:.2f}", f"{r['mean']['psnr_masked_baked']:.2f}",
                f"{r['mean']['iou']:.3f}", r["penetration"]["inside_after"]] for r in m["poses"]])
    rep.images([out / "tryon" / "turntable.gif", out / "tryon" / "walk.gif"], out, ["turntable", "walking cycle"],
               width=240)
    return {r["pose"]: {**{k: r["mean"][k] for k in ("psnr", "psnr_masked", "ssim_masked", "iou", "psnr_masked_baked")},
                        "relit": r["relit"], "garment_vertices_inside_after": r["penetration"]["inside_after"]}
            for r in m["poses"]}


def _mesh_pictures(mesh_dir: Path) -> list:
    """The posed stage-1 mesh (grey) with its voted garment faces (green), front / side / back."""
    import trimesh

    from .mesh.pictures import mesh_pictures
    m = trimesh.load(mesh_dir / "posed.ply", process=False)
    g = trimesh.load(mesh_dir / "garment_posed.ply", process=False)
    parts = [(np.asarray(m.vertices), np.asarray(m.faces), [0.6, 0.6, 0.6])]
    if len(g.faces):
        parts.append((np.asarray(g.vertices) + 0.002 * np.asarray(g.vertex_normals), np.asarray(g.faces),
                      [0.1, 0.6, 0.15]))
    return mesh_pictures(parts, mesh_dir, "view")


def smoke_fit(cfg: DemoConfig, out: Path) -> dict:
    import drjit as dr
    import mitsuba as mi

    from .render import RenderOptions, render
    from .render.proxies import CACHE
    from .report import save_png
    from .shapes import humanoid
    from .surfels import SurfelCloud

    target = SurfelCloud.concat(humanoid(cfg.fit_surfels, garment_fraction=cfg.garment_fraction, seed=1))
    cams = ring_cameras(cfg.fit_views, cfg.camera_distance, cfg.fit_resolution, cfg.fov_y_deg, phase=0.1)
    opts = RenderOptions(K=cfg.K, background=(1.0, 1.0, 1.0), lowpass_extent=0.004)
    with dr.suspend_grad():
        targets = [render(target, c, opts).rgb for c in cams]
        dr.eval(targets)
    rng = np.random.default_rng(7)
    d = target.to_numpy()
    n = len(target)
    start = SurfelCloud.from_numpy(d["means"] + rng.normal(0, 0.004, (n, 3)), d["quats"], d["log_scales"],
                                   np.full(n, 0.0), rgb=rng.random((n, 3)), layers=d["layers"])
    opt = mi.ad.Adam(lr=0.01)
    lrs = {"means": 2e-4, "quats": 2e-3, "log_scales": 5e-3, "opacity_logits": 0.05, "sh": 0.05}
    for k, v in start.parameters().items():
        opt[k] = v
        opt.set_learning_rate({k: lrs[k]})
    losses, psnrs = [], []
    builds0 = CACHE.builds
    t0 = time.perf_counter()
    cur = start
    for it in range(cfg.fit_iterations + 1):
        cur = SurfelCloud(opt["means"], opt["quats"], opt["log_scales"], opt["opacity_logits"], opt["sh"],
                          start.layers)
        loss = mi.Float(0.0)
        mse = 0.0
        for c, tgt in zip(cams, targets):
            o = render(cur, c, opts)
            diff = o.rgb - tgt
            l2 = dr.mean(dr.square(diff.array))
            loss += dr.mean(dr.abs(diff.array))
            mse += float(l2[0])
            if it == 0 and c is cams[0]:
                save_png(out / "fit" / "start.png", o.numpy("rgb"))
        losses.append(float(loss[0]) / len(cams))
        psnrs.append(float(-10 * np.log10(mse / len(cams))))
        if it == cfg.fit_iterations:
            break
        dr.backward(loss)
        opt.step()
    elapsed = time.perf_counter() - t0
    with dr.suspend_grad():
        save_png(out / "fit" / "end.png", render(cur, cams[0], opts).numpy("rgb"))
        save_png(out / "fit" / "target.png", np.asarray(targets[0].numpy()))
    _plot_curve(out / "fit" / "curve.png", losses, psnrs)
    return {"loss": losses, "psnr": psnrs, "seconds_per_iteration": elapsed / cfg.fit_iterations,
            "proxy_builds": CACHE.builds - builds0}


def _plot_curve(path, losses, psnrs):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(4.2, 3.0), dpi=100)
    ax.plot(losses, color="tab:blue")
    ax.set_xlabel("iteration")
    ax.set_ylabel("L1 loss", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(psnrs, color="tab:red")
    ax2.set_ylabel("PSNR (dB)", color="tab:red")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
