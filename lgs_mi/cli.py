"""The ``lgs-mi`` command line.

  lgs-mi [--variant V] [--threads N] demo [-o DIR] [--quick] [--tryon] [--config YAML]
  lgs-mi validate renderer [--json FILE] [--families F ...] [--seeds N] [--mutants [NAME ...]] [--jobs N]
  lgs-mi validate mitsuba [--scan DIR] [--surfels N] [--res N] [-o DIR] [--json FILE]
  lgs-mi validate guidance [--scene S] [--iterations N] [--weights W] [--clip DIR] [-o DIR]
  lgs-mi export RUN --format 3dgs|2dgs|mesh [--layer inner|outer|composite] [--pose canonical|posed] -o FILE
  lgs-mi view RUN|FILE.ply [--port P] [--host H] [--poses OUT]   (interactive, in the browser)
  lgs-mi view SURFELS.ply [MORE.ply ...] -o OUT.png [--size W H] [--eye X Y Z] [--target X Y Z] [--fov DEG]
  lgs-mi dataset SCENE.yaml -o DIR [--res N] [--shading lit|albedo] [--force]   |   lgs-mi dataset --check DIR
  lgs-mi scan SCENE.yaml -o DIR        lgs-mi render SCAN -o DIR [--res N] [--up z|y]
  lgs-mi train stage1 --data DIR -o RUN [--preset quick|default|paper] [--set k=v ...] [--resume]
  lgs-mi mesh RUN [--resolution N] [--threshold M]
  lgs-mi decompose DATASET -o RUN [--preset quick|default|paper] [--set stage2.KEY=V ...] [--resume]
  lgs-mi batch render SCENES_OR_SCANS... -o DIR | batch decompose DATASETS... -o DIR [--preset P] [--set ...]
  lgs-mi batch tryon --bodies RUN... --garments RUN... -o DIR     (each: [--cpus-per-task C] [--gpus-per-task G]
               [--retries N] [--address ray://HOST:PORT] [--workers N]; a rerun continues DIR)
  lgs-mi preprocess IMAGES -o DATASET --masks DIR [--cameras transforms.json | --camera-distance M]
  lgs-mi photos DATASET -o DIR [--background room|white]
  lgs-mi colmap sfm IMAGES -o DIR [--masks DIR] [--intrinsics FX FY CX CY] [--peak-threshold P] [--gt transforms.json]
  lgs-mi colmap import MODEL -o transforms.json      lgs-mi colmap export transforms.json -o MODEL [--text]
  lgs-mi prior render-data -o DIR [--subjects N] [--views V]
  lgs-mi prior train DIR -o WEIGHTS [--steps N] [--resume] [--init W] [--prediction v|epsilon]
  lgs-mi prior sample --prompt TEXT [--pose P] [--weights W] -o GRID.png
  lgs-mi info
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


class _Repeatable(argparse.Action):
    """A list option that may be given more than once: ``--set a=1 --set b=2`` is ``[a=1, b=2]`` (argparse's own
    ``nargs`` keeps only the last). The first use replaces the default, later ones add to it."""

    def __call__(self, parser, namespace, values, option_string=None):
        current = getattr(namespace, self.dest, None)
        # argparse puts the default object itself in the namespace; every use here makes a new list
        items = [] if current is self.default or current is None else current
        setattr(namespace, self.dest, items + list(values))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lgs-mi", description="Layered 2D Gaussian surfels on Mitsuba 3 / Dr.Jit.")
    p.add_argument("--variant", choices=["llvm_ad_rgb", "cuda_ad_rgb"],
                   help="Mitsuba variant (default: $LGS_MI_VARIANT or llvm_ad_rgb)")
    p.add_argument("--threads", type=int, help="Dr.Jit CPU threads (default: all cores)")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="run everything that exists on the built-in scene (renderer cross-check, "
                                    "surfel renders, smoke fit, dataset, the decomposition: stage 1, mesh, "
                                    "stages 2 to 4, the layers scored, reposed; --tryon: a try-on) and write "
                                    "a report")
    d.add_argument("-o", "--out", default="runs/demo", help="output folder (default: runs/demo)")
    d.add_argument("--quick", action="store_true", help="smaller scenes, one validation seed, the tiny dataset")
    d.add_argument("--config", help="demo scene YAML (default: scenes/demo.yaml when present)")
    d.add_argument("--tryon", action="store_true", help="also decompose a second subject (tryon_scene) and dress it "
                                                        "in the first one's garment")

    v = sub.add_parser("validate", help="cross-checks")
    vs = v.add_subparsers(dest="what", required=True)
    vr = vs.add_parser("renderer", help="Dr.Jit renderer vs torch reference vs finite differences")
    vr.add_argument("--json", help="write the full results as JSON")
    vr.add_argument("--families", nargs="+", action=_Repeatable, help="scene families (default: all)")
    vr.add_argument("--seeds", type=int, default=3, help="seeds per family (default 3)")
    vr.add_argument("--mutants", nargs="*", action=_Repeatable, metavar="NAME",
                    help="instead: plant each bug of validation/mutants.py (or those named) in a copy of lgs_mi and "
                         "check that the cross-checks catch it (minutes)")
    vr.add_argument("--jobs", type=int, default=2, help="mutants run at once (default 2)")
    vm = vs.add_parser("mitsuba", help="our render of a surfel cloud sampled on a mesh vs Mitsuba's render of the "
                                       "mesh through its own perspective sensor")
    vm.add_argument("--scan", help="a layered scan folder (lgs-mi scan, or DATASET/gt/meshes/posed) instead of the "
                                   "built-in mesh")
    vm.add_argument("--surfels", type=int, default=30000)
    vm.add_argument("--res", type=int, default=128, help="image size of the rig's cameras")
    vm.add_argument("-o", "--out", default="runs/validate_mitsuba", help="folder for the side-by-side picture")
    vm.add_argument("--json", help="write the results as JSON")
    vg = vs.add_parser("guidance", help="SDS inpainting check: hidden region of a GT inner layer, random colours vs "
                                        "nearest-visible fill vs SDS from the prior")
    vg.add_argument("--scene", default="male_tshirt_trousers", help="scene spec name in scenes/")
    vg.add_argument("--iterations", type=int, default=300)
    vg.add_argument("--surfels", type=int, default=20000)
    vg.add_argument("--weights", help="embedded prior weights (default: the package's)")
    vg.add_argument("--clip", default="", help="CLIP model folder (transformers layout) for the CLIP score "
                                              "(default: LGS_MI_CLIP_PATH; none: not computed)")
    vg.add_argument("-o", "--out", default="runs/validate_guidance", help="folder for the picture and JSON")

    ex = sub.add_parser("export", help="a run's layers as a 3DGS splat PLY (for splat viewers), the 2DGS layout, "
                                       "or a layer mesh (PLY/OBJ/GLB)")
    ex.add_argument("run", help="decomposition run folder, stage run folder, or surfel PLY")
    ex.add_argument("--format", required=True, choices=["3dgs", "2dgs", "mesh"])
    ex.add_argument("--layer", default="composite", choices=["inner", "outer", "composite"])
    ex.add_argument("--pose", default="canonical", choices=["canonical", "posed"])
    ex.add_argument("-o", "--out", required=True, help="output file")

    r = sub.add_parser("view", help="a run's layers (or one 3DGS / surfel PLY) in an interactive browser viewer; "
                                    "or, with -o, render surfel PLY files (2DGS layout) to PNGs")
    r.add_argument("ply", nargs="+", help="a run folder or one PLY file (the viewer), or surfel PLY file(s) with -o "
                                          "(several render together as layers)")
    r.add_argument("-o", "--out", help="output PNG (depth, normal, labels written beside it)")
    r.add_argument("--port", type=int, default=8080, help="viewer: the port to serve on (default 8080)")
    r.add_argument("--host", default="127.0.0.1", help="viewer: the address to serve on (0.0.0.0: every interface)")
    r.add_argument("--poses", help="viewer: a 'lgs-mi repose' / 'tryon' output whose poses join the pose list")
    r.add_argument("--size", nargs=2, type=int, default=[512, 512], metavar=("W", "H"))
    r.add_argument("--eye", nargs=3, type=float, help="camera position (default: in front of the cloud, -Y)")
    r.add_argument("--target", nargs=3, type=float, help="look-at point (default: the cloud's centre)")
    r.add_argument("--fov", type=float, default=45.0, help="vertical field of view, degrees")
    r.add_argument("--K", type=int, default=32, help="K-buffer depth")
    r.add_argument("--background", nargs=3, type=float, default=[1.0, 1.0, 1.0])

    ds = sub.add_parser("dataset", help="build a layered scan from a scene spec and render its dataset; or --check")
    ds.add_argument("scene", nargs="?", help="scene spec YAML (scenes/*.yaml)")
    ds.add_argument("-o", "--out", help="output dataset folder")
    ds.add_argument("--res", type=int, help="image resolution (default: the spec's, else 256)")
    ds.add_argument("--shading", choices=["lit", "albedo"], default="lit")
    ds.add_argument("--force", action="store_true", help="replace an existing different dataset")
    ds.add_argument("--check", metavar="DIR", help="validate an existing dataset folder instead")

    sc = sub.add_parser("scan", help="build the layered scan of a scene spec and export its meshes")
    sc.add_argument("scene", help="scene spec YAML")
    sc.add_argument("-o", "--out", required=True, help="output folder (scan.ply, one file per layer, scan.json)")
    sc.add_argument("--force", action="store_true")

    rs = sub.add_parser("render", help="render a scan (file or 'lgs-mi scan' folder) into a dataset")
    rs.add_argument("scan", help="PLY / OBJ / GLB scan, a 4D-DRESS frame (Meshes_pkl/mesh-fNNNNN.pkl, Y-up by its "
                                 "format), or a folder written by 'lgs-mi scan'")
    rs.add_argument("-o", "--out", required=True)
    rs.add_argument("--res", type=int, default=256)
    rs.add_argument("--up", choices=["z", "y"], default="z", help="up axis of the input file (y: converted)")
    rs.add_argument("--shading", choices=["lit", "albedo"], default="lit")
    rs.add_argument("--force", action="store_true")

    tr = sub.add_parser("train", help="train a decomposition stage")
    trs = tr.add_subparsers(dest="stage", required=True)
    t1 = trs.add_parser("stage1", help="stage 1: one surfel layer for the whole subject, in canonical space")
    t1.add_argument("--data", required=True, help="dataset folder (lgs-mi dataset)")
    t1.add_argument("-o", "--out", required=True, help="run folder")
    t1.add_argument("--preset", default="quick", choices=["quick", "default", "paper"])
    t1.add_argument("--config", help="YAML with Stage1Config fields (applied after the preset)")
    t1.add_argument("--set", nargs="*", action=_Repeatable,
                    default=[], metavar="KEY=VALUE", help="overrides, e.g. iterations=300")
    t1.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")

    de = sub.add_parser("decompose", help="the layered decomposition: stage 1 -> mesh + garment vote -> stage 2 "
                                          "(inner layer) -> stage 3 (outer layer) -> stage 4 (both together), layers, "
                                          "evaluation, report")
    de.add_argument("data", help="dataset folder (lgs-mi dataset or lgs-mi preprocess)")
    de.add_argument("-o", "--out", required=True, help="run folder (one sub-folder per stage)")
    de.add_argument("--preset", default="quick", choices=["quick", "default", "paper"])
    de.add_argument("--set", nargs="*", action=_Repeatable, default=[], metavar="KEY=VALUE",
                    help="overrides per stage, e.g. stage2.dummy=false stage3.scale_clip=none stage4.enabled=false")
    de.add_argument("--resume", action="store_true", help="continue at the stage and iteration where it stopped")

    rp = sub.add_parser("repose", help="a decomposed run's layers in new poses (surfels bound to the layer meshes, "
                                       "LBS, Laplacian de-penetration), scored against the generator's re-posed scan")
    rp.add_argument("run", help="lgs-mi decompose run folder")
    rp.add_argument("--pose", nargs="+", action=_Repeatable,
                    default=["arms_raised", "seated_bend"], metavar="NAME|FILE",
                    help="named poses (arms_raised, seated_bend, walking, t_pose, random-<seed>, ...) or JSON/YAML "
                         "files of bone rotations (a list of them: an animated sequence)")
    rp.add_argument("-o", "--out", required=True, help="output folder")
    rp.add_argument("--views", type=int, default=6, help="held-out test cameras per pose")
    rp.add_argument("--no-gif", action="store_true", help="skip the turntable and walking-cycle GIFs")
    rp.add_argument("--dino", default="", help="DINOv2 folder (transformers layout) for the DINO similarity; "
                                               "default LGS_MI_DINO_PATH, else not computed")
    rp.add_argument("--no-relight", action="store_true", help="keep the colours as learnt in every pose (a lit "
                                                          "generated dataset's layers are relit by its lights)")
    to = sub.add_parser("tryon", help="the garment of one decomposed run on the body of another, in any pose, scored "
                                      "against the generator's scan of that body in that garment")
    to.add_argument("--body", required=True, help="decompose run whose body and inner layer are kept")
    to.add_argument("--garment", required=True, help="decompose run whose outer garment is worn")
    to.add_argument("--pose", nargs="*", action=_Repeatable,
                    default=["arms_raised"], metavar="NAME|FILE", help="as for repose")
    to.add_argument("-o", "--out", required=True, help="output folder")
    to.add_argument("--views", type=int, default=6, help="held-out test cameras per pose")
    to.add_argument("--no-gif", action="store_true", help="skip the turntable and walking-cycle GIFs")
    to.add_argument("--dino", default="", help="as for repose")
    to.add_argument("--no-relight", action="store_true", help="as for repose")

    ba = sub.add_parser("batch", help="many subjects on Ray (local by default): datasets, decompositions, try-on "
                                      "pairs; one task per subject and step, resumable (DIR/manifest.json)")
    bas = ba.add_subparsers(dest="batch", required=True)
    b_r = bas.add_parser("render", help="datasets from scene specs, variation files, scans and scan collections")
    b_r.add_argument("inputs", nargs="+", help="scene spec / variation YAML, scan file, scan folder, collection, "
                                               "4D-DRESS frame, take or any folder above takes")
    b_r.add_argument("--res", type=int, help="image resolution (default: a spec's own, else 256)")
    b_r.add_argument("--shading", choices=["lit", "albedo"], default="lit")
    b_r.add_argument("--up", choices=["z", "y"], default="z", help="up axis of scan files")
    b_d = bas.add_parser("decompose", help="decompose datasets (stage 1 -> mesh -> stage 2 -> stage 3 -> stage 4 -> layers)")
    b_d.add_argument("inputs", nargs="+", help="dataset folders, or a subjects YAML ({subjects: [{data, name, set}]})")
    b_d.add_argument("--preset", default="quick", choices=["quick", "default", "paper"])
    b_d.add_argument("--set", nargs="*", action=_Repeatable,
                     default=[], metavar="stageN.KEY=V", help="for every subject")
    b_t = bas.add_parser("tryon", help="every body run wearing every other run's garment")
    b_t.add_argument("--bodies", nargs="+", action=_Repeatable,
                     required=True, help="decompose runs whose bodies are dressed")
    b_t.add_argument("--garments", nargs="+", action=_Repeatable,
                     required=True, help="decompose runs whose garments are worn")
    b_t.add_argument("--pose", nargs="*", action=_Repeatable,
                     default=["arms_raised"], metavar="NAME|FILE", help="as for tryon")
    b_t.add_argument("--views", type=int, default=6)
    b_t.add_argument("--no-gif", action="store_true")
    for b in (b_r, b_d, b_t):
        b.add_argument("-o", "--out", required=True, help="the batch folder (created; a rerun continues it)")
        b.add_argument("--cpus-per-task", type=float, default=1.0, help="CPUs each task reserves (its Dr.Jit threads)")
        b.add_argument("--gpus-per-task", type=float, default=0.0, help="GPUs each task reserves (cuda variant)")
        b.add_argument("--retries", type=int, default=2, help="Ray retries of a task whose worker died")
        b.add_argument("--address", default="", help="a Ray cluster (ray://HOST:PORT or HOST:PORT); default "
                                                     "$RAY_ADDRESS, else a local Ray on this machine")
        b.add_argument("--workers", type=int, default=0, help="CPUs of the local Ray (default: every core)")

    me = sub.add_parser("mesh", help="mesh a stage-1 run: TSDF, garment vote, coarse garment layer, evaluation")
    me.add_argument("run", help="stage-1 run folder")
    me.add_argument("--resolution", type=int, default=256, help="voxels along the subject's diagonal")
    me.add_argument("--threshold", type=float, default=0.015, help="garment surfel distance to the garment mesh (m)")

    pp = sub.add_parser("preprocess", help="photos + label masks -> a dataset: COLMAP cameras (or given ones), "
                                           "body fit, body.json")
    pp.add_argument("images", help="folder of RGB photos of one static person (PNG/JPEG)")
    pp.add_argument("-o", "--out", required=True, help="dataset folder to write")
    pp.add_argument("--masks", help="label maps with the images' names (.png): 0 background, 1 skin, 2 outer "
                                    "garment, 3 inner garment")
    pp.add_argument("--cameras", help="transforms.json with the cameras (skips COLMAP)")
    pp.add_argument("--camera-distance", type=float,
                    help="median camera-to-subject distance in metres (COLMAP's metric scale)")
    pp.add_argument("--intrinsics", nargs=4, type=float, metavar=("FX", "FY", "CX", "CY"),
                    help="known intrinsics for COLMAP, kept fixed")
    pp.add_argument("--test-every", type=int, default=9, help="hold out every n-th image as a test view")
    pp.add_argument("--gt", help="GT dataset or photos folder (evaluation only: camera and body-fit errors)")
    pp.add_argument("--force", action="store_true", help="replace an existing different lgs-mi capture")

    ph = sub.add_parser("photos", help="a dataset's training views as a capture: RGB photos + masks, cameras "
                                       "withheld (gt_transforms.json is kept for evaluation only)")
    ph.add_argument("dataset", help="dataset folder (lgs-mi dataset)")
    ph.add_argument("-o", "--out", required=True)
    ph.add_argument("--background", choices=["room", "white"], default="room",
                    help="static textured room behind the subject (default) or white")
    ph.add_argument("--force", action="store_true", help="replace an existing different lgs-mi photos folder")

    co = sub.add_parser("colmap", help="cameras from photos with COLMAP; COLMAP model import/export")
    cos = co.add_subparsers(dest="what", required=True)
    cs = cos.add_parser("sfm", help="structure from motion over a folder of RGB images")
    cs.add_argument("images", help="folder of PNG/JPEG images (one subject, static, many views)")
    cs.add_argument("-o", "--out", required=True, help="output folder: transforms.json, sparse/, sfm.json")
    cs.add_argument("--masks", help="label maps (same names); used only with --use-masks")
    cs.add_argument("--use-masks", action="store_true", help="restrict features to the subject (usually worse)")
    cs.add_argument("--intrinsics", nargs=4, type=float, metavar=("FX", "FY", "CX", "CY"),
                    help="known pinhole intrinsics, kept fixed (recommended when known)")
    cs.add_argument("--peak-threshold", type=float, default=0.002, help="SIFT peak threshold (default 0.002)")
    cs.add_argument("--mapper", choices=["incremental", "global"], default="incremental")
    cs.add_argument("--gt", help="GT transforms.json (e.g. photos/gt_transforms.json): report camera errors")
    ci = cos.add_parser("import", help="COLMAP model (binary or text) -> transforms.json")
    ci.add_argument("model", help="COLMAP sparse model folder")
    ci.add_argument("-o", "--out", required=True, help="transforms.json to write")
    ce = cos.add_parser("export", help="transforms.json -> COLMAP model")
    ce.add_argument("transforms", help="transforms.json")
    ce.add_argument("-o", "--out", required=True, help="model folder to write")
    ce.add_argument("--text", action="store_true", help="text model instead of binary")

    pr = sub.add_parser("prior", help="the embedded diffusion prior: render its training data, train it, sample it")
    prs = pr.add_subparsers(dest="what", required=True)
    prd = prs.add_parser("render-data", help="Mitsuba renders of random dressed Anny bodies with captions and "
                                             "OpenPose skeletons (resumable)")
    prd.add_argument("-o", "--out", required=True)
    prd.add_argument("--subjects", type=int, default=300)
    prd.add_argument("--views", type=int, default=12, help="SDS cameras per subject")
    prd.add_argument("--resolution", type=int, default=64)
    prd.add_argument("--seed", type=int, default=0)
    prt = prs.add_parser("train", help="train the prior on render-data output; writes fp16 safetensors")
    prt.add_argument("data")
    prt.add_argument("-o", "--out", required=True, help="weights file (.safetensors); WEIGHTS.ckpt beside it")
    prt.add_argument("--steps", type=int, default=6000)
    prt.add_argument("--batch", type=int, default=16)
    prt.add_argument("--threads", type=int, default=2, help="torch threads")
    prt.add_argument("--resume", action="store_true", help="continue from WEIGHTS.ckpt (more --steps extends)")
    prt.add_argument("--init", default="", help="start from these weights (same architecture), e.g. to fine-tune")
    prt.add_argument("--prediction", choices=("v", "epsilon"), default="v", help="what the network predicts")
    prt.add_argument("--lr", type=float, default=4e-4)
    prt.add_argument("--eval-every", type=int, default=1000, help="held-out evaluation every N steps")
    prs_ = prs.add_parser("sample", help="an image grid from the prior for a prompt and a body pose")
    prs_.add_argument("--prompt", required=True, help='e.g. "a photo of a man wearing pants and a white tank top"')
    prs_.add_argument("--pose", default="canonical", help="canonical, sds (arms lowered) or a named pose")
    prs_.add_argument("--phenotype", default="male", help="body preset (male, female, ...)")
    prs_.add_argument("--weights", help="weights file (default: the package's)")
    prs_.add_argument("--views", type=int, default=8, help="azimuths around the body")
    prs_.add_argument("--per-view", type=int, default=2, help="samples per view (different seeds)")
    prs_.add_argument("--scale", type=float, default=3.0, help="classifier-free guidance scale")
    prs_.add_argument("--steps", type=int, default=100, help="sampling steps (ancestral DDPM)")
    prs_.add_argument("-o", "--out", required=True, help="output PNG")

    sub.add_parser("info", help="print the backend, LLVM and package versions")
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from . import backend
    try:
        backend.init(args.variant, args.threads)
    except backend.BackendError as e:
        print(f"lgs-mi: {e}", file=sys.stderr)
        return 2
    try:
        return _COMMANDS[args.command](args)
    except (ValueError, FileNotFoundError) as e:
        print(f"lgs-mi: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        if type(e).__name__ != "NaNError":
            raise
        print(f"lgs-mi: stopped: {e}", file=sys.stderr)
        return 3


def _cmd_preprocess(args) -> int:
    import json

    from .dataset.colmap import SfMError, SfMOptions
    from .dataset.preprocess import preprocess
    sfm = SfMOptions(intrinsics=tuple(args.intrinsics) if args.intrinsics else None, threads=args.threads or 2)
    try:
        rep = preprocess(args.images, args.out, args.masks, args.cameras, args.camera_distance, args.test_every,
                         sfm, force=args.force)
    except SfMError as e:
        print(f"lgs-mi: preprocess: {e}", file=sys.stderr)
        return 4
    out = Path(args.out)
    c = rep["cameras"]
    if c["source"] == "colmap":
        print(f"cameras: COLMAP registered {c['registered']}/{c['images']} images, mean reprojection error "
              f"{c['mean_reprojection_error_px']:.2f} px")
    r = rep["fit"]["residuals"]
    print(f"body fit: {rep['seconds']['body_fit']:.0f} s; mean distance outside the silhouette "
          f"{r['inside_px_mean']:.2f} px, skin pixels to the body {r['skin_px_mean']:.2f} px")
    if args.gt:
        from .dataset.preprocess import evaluate_against_gt
        ev = evaluate_against_gt(out, args.gt)
        rep["gt_evaluation"] = ev
        (out / "preprocess.json").write_text(json.dumps(rep, indent=1, default=float))
        for line in ev["lines"]:
            print("  " + line)
    print(f"wrote {out} (check: lgs-mi dataset --check {out}; train: lgs-mi train stage1 --data {out} -o RUN)")
    return 0


def _cmd_photos(args) -> int:
    from .dataset.photos import export_photos
    s = export_photos(args.dataset, args.out, args.background, force=args.force)
    print(f"wrote {s['images']} photos ({s['background']} background) to {args.out}")
    return 0


def _cmd_colmap(args) -> int:
    import json

    from .dataset import colmap as C
    if args.what == "import":
        tf = C.import_colmap_to_transforms(args.model, args.out)
        print(f"wrote {args.out}: {len(tf['frames'])} cameras")
        return 0
    if args.what == "export":
        C.export_transforms_to_colmap(args.transforms, args.out, binary=not args.text)
        print(f"wrote COLMAP model {args.out}")
        return 0
    from .outputs import check_target, mark
    out = Path(args.out)
    check_target(out, "sfm", force=False, same=True)   # an earlier 'colmap sfm' folder is rewritten
    mark(out, "sfm")
    opts = C.SfMOptions(peak_threshold=args.peak_threshold, intrinsics=tuple(args.intrinsics) if args.intrinsics
                        else None, use_masks=args.use_masks, mapper=args.mapper, threads=args.threads or 2)
    try:
        r = C.run_sfm(args.images, out / "work", opts, mask_dir=args.masks)
    except C.SfMError as e:
        print(f"lgs-mi: colmap: {e}", file=sys.stderr)
        return 4
    rep = r.summary()
    rep["rig_problems"] = C.check_rig(r.cameras)
    if args.gt:
        gt = C.transforms_cameras(C.read_transforms(args.gt))
        e = C.camera_errors(r.cameras, gt)
        rep["gt_errors"] = {k: v for k, v in e.items() if k != "per_image"}
        rep["gt_per_image"] = e["per_image"]
    C.write_colmap_model(r.cameras, out / "sparse")
    (out / "transforms.json").write_text(json.dumps(C.cameras_to_transforms(r.cameras,
                                                                            str(Path(args.images).resolve()) + "/"),
                                                    indent=1))
    (out / "sfm.json").write_text(json.dumps(rep, indent=1))
    print(f"registered {rep['registered']}/{rep['images']} images, {rep['points3D']} points, mean reprojection "
          f"error {rep['mean_reprojection_error_px']:.2f} px")
    if r.failed:
        print(f"  not registered: {', '.join(r.failed[:12])}{' ...' if len(r.failed) > 12 else ''}")
    for p in rep["rig_problems"]:
        print(f"  rig check: {p}")
    if args.gt:
        g = rep["gt_errors"]
        print(f"  against GT: rotation {g['rotation_deg_median']:.3f}° median / {g['rotation_deg_max']:.3f}° max, "
              f"centre {100 * g['centre_rel_median']:.2f} % / {100 * g['centre_rel_max']:.2f} % of the camera "
              f"distance; wrong (>5° or >5 %): {len(g['wrong'])}")
    print(f"wrote {out / 'transforms.json'} (COLMAP frame), {out / 'sparse'}, {out / 'sfm.json'}")
    ok = not r.failed and not rep["rig_problems"]
    return 0 if ok else 5


def _cmd_demo(args) -> int:
    from .demo import REPO_SCENE, DemoConfig, run_demo
    if args.config:
        cfg = DemoConfig.from_yaml(args.config)
    elif REPO_SCENE.is_file():
        cfg = DemoConfig.from_yaml(REPO_SCENE)
    else:
        cfg = DemoConfig()
    if args.quick:
        cfg = cfg.quick()
    if args.tryon:
        cfg.tryon = True
    s = run_demo(args.out, cfg)
    ds = s.get("dataset")
    print(f"report: {Path(args.out) / 'report.html'}  ({s['elapsed_s']:.0f} s; "
          f"fit PSNR {s['fit']['psnr'][0]:.1f} -> {s['fit']['psnr'][-1]:.1f} dB; "
          f"validation {'PASS' if s['validation']['pass'] else 'FAIL'}"
          + (f"; dataset {ds['scene']} {'OK' if ds['check_ok'] else 'FAILED'}" if ds else "") + ")")
    if (Path(args.out) / "decompose" / "layers").is_dir():
        print(f"orbit the layers in the browser: lgs-mi view {Path(args.out) / 'decompose'}")
    return 0 if s["pass"] else 1


def _cmd_validate(args) -> int:
    if args.what == "guidance":
        from .guidance.embedded import EmbeddedPrior
        from .guidance.validate import GuidanceValidationConfig, format_table, run_guidance_validation
        cfg = GuidanceValidationConfig(scene=args.scene, iterations=args.iterations, surfels=args.surfels,
                                       clip_path=args.clip)
        r = run_guidance_validation(cfg, EmbeddedPrior(args.weights), out=args.out)
        print(format_table(r))
        print(f"wrote {args.out}/guidance_validation.png and .json")
        c = r["conditions"]
        return 0 if c["sds"]["psnr_hidden"] > c["random"]["psnr_hidden"] else 1
    if args.what == "mitsuba":
        from lgs_mi_validation import mitsuba_check as mc
        meshes, source = None, "built-in mesh"
        if args.scan:
            from .scan.loaders import load_scan
            meshes, source = load_scan(args.scan).combined_meshes(), f"scan {args.scan}"
        r = mc.run_mitsuba_check(mc.MitsubaCheckConfig(surfels=args.surfels, resolution=args.res), meshes, source,
                                 out=args.out)
        print(mc.format_table(r))
        print(f"wrote {args.out}/validate_mitsuba.png (per camera: ours | Mitsuba | depth error)")
        if args.json:
            from .report import write_json
            write_json(args.json, r)
        return 0 if r["pass"] else 1
    if args.mutants is not None:
        from lgs_mi_validation import mutants
        s = mutants.run_mutants(args.mutants or None, args.families, jobs=args.jobs)
        print(mutants.format_table(s))
        if args.json:
            from .report import write_json
            write_json(args.json, s)
        return 0 if s["pass"] else 1
    from lgs_mi_validation import crosscheck
    s = crosscheck.run(args.families, seeds=tuple(range(args.seeds)))
    print(crosscheck.format_table(s))
    if args.json:
        crosscheck.write_json(s, args.json)
        print(f"wrote {args.json}")
    return 0 if s["pass"] else 1


def _cmd_export(args) -> int:
    from .export import export_run
    p = export_run(args.run, args.format, args.out, layer=args.layer, pose=args.pose)
    print(f"wrote {p}")
    return 0


def _cmd_view(args) -> int:
    import numpy as np

    if args.out is None:
        if len(args.ply) != 1 or not (Path(args.ply[0]).is_dir() or Path(args.ply[0]).suffix.lower() == ".ply"):
            raise ValueError("view: give one run folder or PLY file (the interactive viewer), or surfel PLY files "
                             "and -o OUT.png")
        import time

        from .viewer import open_viewer
        v = open_viewer(args.ply[0], args.poses, args.host, args.port)
        print(f"lgs-mi viewer of {args.ply[0]}: open {v.url} in a browser (Ctrl-C stops it)", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            v.stop()
        return 0
    from .render import Camera, RenderOptions, render
    from .report import output_images
    from .surfels import SurfelCloud
    clouds = [SurfelCloud.load_ply(p) for p in args.ply]
    pts = np.concatenate([np.asarray(c.means.numpy()) for c in clouds])
    lo, hi = pts.min(0), pts.max(0)
    target = np.array(args.target) if args.target else 0.5 * (lo + hi)
    if args.eye:
        eye = np.array(args.eye)
    else:
        extent = float(np.linalg.norm(hi - lo))
        eye = target + np.array([0.0, -1.2 * extent / np.tan(np.radians(args.fov) / 2) / 2 - extent / 2, 0.0])
    w, h = args.size
    cam = Camera.look_at(eye, target, width=w, height=h, fov_y_deg=args.fov)
    out = render(clouds, cam, RenderOptions(K=args.K, background=tuple(args.background)))
    stem = Path(args.out)
    paths = output_images(out, stem.with_suffix(""))
    paths["rgb"].replace(stem)
    st = out.stats
    print(f"wrote {stem} (+ depth/normal/labels); {len(pts)} surfels, {st['hits_per_hit_ray']:.1f} hits per hit ray, "
          f"{st['saturated_rays']} rays saturated K={st['K']}")
    return 0


def _cmd_dataset(args) -> int:
    from .dataset.check import check_dataset
    if args.check:
        r = check_dataset(args.check)
        cc, bc = r.get("convention_check"), r.get("body_check")
        print(f"{args.check}: {r['frames']} frames {r['size'][0]}x{r['size'][1]}, labels {r['labels_seen']}"
              + (f"; convention check {cc['fraction']:.4f} of {cc['visible_face_centres']} visible face centres "
                 f"on their own label (worst frame {cc['worst_agreement']:.3f}, worst camera violations "
                 f"{cc['worst_violations']:.3f})" if cc else "")
              + (f"; capture: {bc['fraction']:.4f} of the fitted body's vertices on the subject" if bc else ""))
        for p in r["problems"]:
            print(f"  problem: {p}")
        print("OK" if r["ok"] else "FAILED")
        return 0 if r["ok"] else 1
    if not args.scene or not args.out:
        raise ValueError("dataset: give SCENE.yaml and -o DIR (or --check DIR)")
    from .dataset.build import dataset_from_spec
    from .scan.layered import load_spec
    meta = dataset_from_spec(load_spec(args.scene), args.out, args.res, args.shading, args.force, where=args.scene)
    print(f"wrote {args.out}: {meta['views']} views at {meta['rig']['resolution']}², {meta['seconds']:.0f} s; checks "
          f"{meta['checks']}")
    print("dataset check:", "OK" if meta["check_ok"] else "FAILED " + "; ".join(meta["problems"]))
    return 0 if meta["check_ok"] else 1


def _cmd_scan(args) -> int:
    from .scan.layered import build_scan, load_spec
    spec = load_spec(args.scene)
    from .outputs import check_target, commit, staging
    out = Path(args.out)
    check_target(out, "scan", args.force)
    scan = build_scan(spec)
    tmp = staging(out, "scan")
    files = scan.export(tmp)
    commit(tmp, out, "scan")
    print(f"wrote {out}: {', '.join(files.values())}; checks {scan.checks}")
    return 0


def _cmd_render_scan(args) -> int:
    from .dataset.build import dataset_from_scan
    meta = dataset_from_scan(args.scan, args.out, args.res, args.up, args.shading, args.force)
    print(f"wrote {args.out}: {meta['views']} views at {args.res}², {meta['seconds']:.0f} s")
    return 0


def _cmd_train(args) -> int:
    from .train.config import stage1_config
    from .train.stages.whole import run_stage1
    cfg = stage1_config(args.preset, args.config, args.set)
    m = run_stage1(args.data, args.out, cfg, resume=args.resume)
    f = m["final"]["mean"]
    print(f"{args.out}: {m['iterations']} iterations, {m['surfels']} surfels, {m['seconds']:.0f} s; held-out PSNR "
          f"{f['psnr']:.2f} dB (masked {f['psnr_masked']:.2f}), SSIM {f['ssim']:.4f}; report {args.out}/report.html")
    return 0


def _cmd_batch(args) -> int:
    from . import backend
    from .batch import subjects as S
    from .batch.runner import BatchOptions, run_batch
    if args.batch == "render":
        subs = S.render_subjects(args.inputs, args.res, args.shading, args.up)
    elif args.batch == "decompose":
        subs = S.decompose_subjects(args.inputs, args.preset, args.set)
    else:
        subs = S.tryon_subjects(args.bodies, args.garments, args.pose, args.views, not args.no_gif)
    opts = BatchOptions(args.cpus_per_task, args.gpus_per_task, args.retries, args.address, args.workers,
                        backend.variant())
    s = run_batch(args.batch, subs, args.out, opts)
    print((Path(args.out) / "summary.txt").read_text(), end="")
    print(f"summary {s['summary']}")
    return 0 if s["states"].get("done", 0) == s["subjects"] else 1


def _cmd_decompose(args) -> int:
    from .pipeline.decompose import decompose_config, run_decompose
    cfg = decompose_config(args.preset, args.set)
    m = run_decompose(args.data, args.out, cfg, resume=args.resume)
    c, L = m["composite"], m["layers"]
    line = (f"{args.out}: recomposition {c['psnr']:.2f} dB (masked {c['psnr_masked']:.2f}) on {m['views']} held-out "
            f"views")
    if "inner_psnr_hidden" in L:
        line += f"; inner layer under the garment {L['inner_psnr_hidden']:.2f} dB"
    if "outer_iou" in L:
        line += f"; outer IoU {L['outer_iou']:.3f}"
    if m.get("body_under_garment"):
        line += f"; body-under-garment error {1000 * m['body_under_garment']['mean_m']:.1f} mm mean"
    print(line + f"; report {args.out}/report.html")
    return 0


def _print_poses(out, m) -> None:
    for r in m["poses"]:
        s, pen = r["mean"], r["penetration"]
        dn = r["dino_similarity"]
        print(f"  {r['pose']}: PSNR {s['psnr']:.2f} dB, masked {s['psnr_masked']:.2f} dB{' relit' if r['relit'] else ''} "
              f"(colours as learnt {s['psnr_masked_baked']:.2f}, against the GT in the capture pose's light "
              f"{s['psnr_masked_capture_light']:.2f}), IoU {s['iou']:.3f}, DINO "
              f"{f'{dn:.3f}' if isinstance(dn, float) else dn} on {r['views']} views; garment vertices inside the "
              f"body {pen['inside_before']} -> {pen['inside_after']}")
    print(f"report {out}/report.html")


def _cmd_repose(args) -> int:
    from .pipeline.repose import parse_pose, run_repose
    poses = [parse_pose(p) for p in args.pose]
    _print_poses(args.out, run_repose(args.run, poses, args.out, args.views, not args.no_gif, dino=args.dino,
                                      relight=not args.no_relight))
    return 0


def _cmd_tryon(args) -> int:
    from .pipeline.repose import parse_pose, run_tryon
    poses = [parse_pose(p) for p in args.pose]
    _print_poses(args.out, run_tryon(args.body, args.garment, poses, args.out, args.views, not args.no_gif,
                                     dino=args.dino, relight=not args.no_relight))
    return 0


def _cmd_mesh(args) -> int:
    from .pipeline.mesh import run_mesh
    m = run_mesh(args.run, args.resolution, args.threshold)
    extra = (f"; Chamfer {m['chamfer_mm']:.1f} mm, F@5mm {m['fscore_5mm']:.3f}, F@10mm {m['fscore_10mm']:.3f}, "
             f"garment IoU {m['garment_iou']:.3f}") if "chamfer_mm" in m else ""
    print(f"{args.run}/mesh: {m['faces']} faces, {m['garment_faces']} garment faces, {m['garment_surfels']} garment "
          f"surfels{extra}")
    return 0


def _cmd_prior(args) -> int:
    if args.what == "render-data":
        from .guidance.prior_data import render_prior_data
        meta = render_prior_data(args.out, subjects=args.subjects, views=args.views, resolution=args.resolution,
                                 seed=args.seed)
        n = sum(len(c) for c in meta["shards"].values())
        print(f"wrote {n} images of {args.subjects} subjects to {args.out}")
        return 0
    if args.what == "train":
        import json

        from .guidance.prior_train import PriorTrainConfig, train_prior
        cfg = PriorTrainConfig(steps=args.steps, batch=args.batch, threads=args.threads, init=args.init, lr=args.lr,
                               eval_every=args.eval_every)
        cfg.model.prediction = args.prediction
        meta = Path(args.data) / "captions.json"
        if meta.is_file():      # the model's input size is the data's
            cfg.model.resolution = int(json.loads(meta.read_text())["settings"]["resolution"])
        r = train_prior(args.data, args.out, cfg, resume=args.resume)
        ev = r["eval"][-1]
        print(f"wrote {args.out}: {r['steps']} steps, {r['parameters']} parameters; held-out ε-MSE at t∈[400,600] "
              f"{ev['model']:.4f} (trivial: zero {ev['zero']:.4f}, mean image {ev['mean_image']:.4f}); x₀-MSE at "
              f"t∈[700,900]: " + ", ".join(f"{k} {v:.4f}" for k, v in ev["x0_high_t"].items()))
        return 0
    from .guidance.sampling import sample_grid
    path = sample_grid(args.prompt, args.pose, args.phenotype, args.out, weights=args.weights, views=args.views,
                       per_view=args.per_view, scale=args.scale, steps=args.steps)
    print(f"wrote {path}")
    return 0


def _cmd_info(args) -> int:
    import drjit as dr
    import mitsuba as mi

    from . import __version__, backend
    v = backend.variant()
    print(f"lgs-mi {__version__}; Mitsuba {mi.__version__}; Dr.Jit {dr.__version__}; variant {v}")
    if v.startswith("llvm"):
        print(f"LLVM {'.'.join(map(str, dr.detail.llvm_version()))}; threads {dr.thread_count()}")
    return 0


_COMMANDS = {"demo": _cmd_demo, "validate": _cmd_validate, "export": _cmd_export, "view": _cmd_view, "dataset": _cmd_dataset,
             "scan": _cmd_scan, "render": _cmd_render_scan, "train": _cmd_train, "mesh": _cmd_mesh,
             "decompose": _cmd_decompose, "batch": _cmd_batch, "repose": _cmd_repose, "tryon": _cmd_tryon,
             "preprocess": _cmd_preprocess, "photos": _cmd_photos, "colmap": _cmd_colmap, "prior": _cmd_prior,
             "info": _cmd_info}

if __name__ == "__main__":
    sys.exit(main())
