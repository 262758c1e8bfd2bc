"""Evidence that SDS inpaints (``lgs-mi validate guidance``).

On a synthetic subject (a scene spec): the GT inner layer (body + inner garments) as dense surfels sampled by area
on its meshes, coloured from their textures. Surfels the outer garment hides — those whose outward normal ray
meets the outer garment within ``hide_distance`` — form the *hidden region*. Their colours are replaced by random
ones, and then

- **random**: left so;
- **nearest**: each takes the colour of its nearest visible surfel (a simple inpainting baseline);
- **SDS**: only the hidden surfels' colours are optimised with SDS from the prior (the visible ones fixed), with
  the caption of the GT inner layer ("a photo of a man wearing navy pants").

Reported per condition: CLIP score of the renders against the caption where CLIP weights are given
(``clip_score``), and PSNR and SSIM inside the hidden region (pixels where hidden surfels carry ≥ 50 % of the
weight) of renders from ``eval_views`` cameras around the subject, against renders of the same surfels with their GT
colours (so geometry and renderer are the same and only the inpainted colours differ).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


@dataclass
class GuidanceValidationConfig:
    scene: str = "male_tshirt_trousers"
    surfels: int = 20000
    iterations: int = 300
    batch: int = 2
    lr: float = 0.02
    guidance_scale: float = 3.0      # the embedded prior's: 7.5 over-saturated (hidden PSNR 14.68 dB against 17.77)
    resolution: int = 128            # SDS and evaluation renders
    eval_views: int = 8
    hide_distance: float = 0.08      # m along the outward normal
    seed: int = 0
    clip_path: str = ""              # CLIP folder for the paper's CLIP score (or LGS_MI_CLIP_PATH); none: not computed
    zoom_prob: float = 0.2           # share of SDS views that are torso close-ups (recipe: the back zoom-in, p 0.2)
    zoom_all_sides: bool = False     # close-ups from every azimuth (the recipe's back zoom looks from behind only)


def _colour_name(rgb_linear) -> str:
    from ..scan.textures import parse_color
    from .prior_data import PALETTE
    best = min(PALETTE, key=lambda k: float(np.sum((parse_color(PALETTE[k]) ** (1 / 2.2)
                                                    - np.asarray(rgb_linear) ** (1 / 2.2)) ** 2)))
    return best


def inner_caption(spec: dict, gender: str) -> str:
    """The paper-style caption of a spec's inner layer (what SDS should paint under the outer garment)."""
    from ..scan.textures import parse_color
    from .prior_data import BOTTOMS
    parts = []
    for g in spec["garments"]:
        if g.get("kind") in BOTTOMS:
            parts.append(f"{_colour_name(parse_color(g.get('texture', {}).get('color', '#3060a0')))} "
                         f"{BOTTOMS[g['kind']]}")
    tops = [g for g in spec["garments"] if g.get("kind") == "tanktop"]
    if tops:
        parts.append(f"a {_colour_name(parse_color(tops[0].get('texture', {}).get('color', '#3060a0')))} tank top")
    return f"a photo of a {gender} wearing " + (" and ".join(parts) if parts else "nothing")


def layer_surfels(scan, n: int, rng, hide_distance: float):
    """(means, normals, colours (linear), hidden mask, total area m²) sampled by area on the inner layer's
    meshes."""
    import drjit as dr
    import mitsuba as mi

    from ..dataset.mitsuba_gt import GTScene
    from ..scan.mesh import sample_surface_points
    P, N, C, area = sample_surface_points(scan.layer_meshes("inner"), n, rng)
    outer = scan.layer_meshes("outer")
    if not outer:
        raise ValueError(f"scene {scan.name}: no outer garment, so nothing is hidden to inpaint")
    sc = GTScene(outer).scene
    o = P + 1e-4 * N
    ray = mi.Ray3f(mi.Point3f(*[mi.Float(o[:, i].astype(np.float32)) for i in range(3)]),
                   mi.Vector3f(*[mi.Float(N[:, i].astype(np.float32)) for i in range(3)]))
    ray.maxt = mi.Float(hide_distance)
    hidden = np.asarray(dr.detach(sc.ray_test(ray)).numpy(), bool)
    return P, N, C, hidden, area


def _cloud(P, N, C, hidden, sigma, rng):
    from ..geometry import quats_from_normals
    from ..surfels import SurfelCloud
    n = len(P)
    return SurfelCloud.from_numpy(P, quats_from_normals(N, rng), np.full((n, 2), np.log(sigma)),
                                  np.full(n, 4.0), rgb=C, layers=hidden.astype(np.int64))


def run_guidance_validation(cfg: GuidanceValidationConfig, prior=None, out=None, progress=print) -> dict:
    import drjit as dr
    import mitsuba as mi
    import torch
    from scipy.spatial import cKDTree

    from .. import backend
    from ..body.keypoints import openpose18
    from ..metrics import psnr, ssim
    from ..render import RenderOptions, render
    from ..scan.layered import build_scan, load_spec
    from ..surfels import SH_C0
    from ..train.optim import adam_numpy
    from .cameras import SDSCameraSampler, orbit_camera
    from .config import SDSCameraConfig
    from .embedded import EmbeddedPrior
    from .config import GuidanceConfig
    from .hook import skeleton_batch
    from .sds import SDS
    backend.init()
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    spec_path = ROOT / "scenes" / f"{cfg.scene}.yaml"
    if not spec_path.is_file():
        raise ValueError(f"scene {cfg.scene!r}: no {spec_path}")
    scan = build_scan(load_spec(spec_path), texture_size=256)
    body = scan.body_instance
    gender = "woman" if float(body.phenotype.get("gender", 0)) > 0.5 else "man"
    caption = inner_caption(scan.spec, gender)
    P, N, C, hidden, area = layer_surfels(scan, cfg.surfels, rng, cfg.hide_distance)
    if hidden.sum() < 10:
        raise ValueError(f"scene {cfg.scene}: only {hidden.sum()} surfels are hidden by the outer garment")
    sigma = 1.2 * np.sqrt(area / len(P))     # random sampling leaves gaps at 0.8
    prior = prior or EmbeddedPrior()
    kp = dict(zip(body.keypoint_labels, body.keypoints))
    pelvis = 0.5 * (kp["left_hip"] + kp["right_hip"])
    height = float(np.ptp(body.vertices[:, 2]))
    fx = 0.5 * cfg.resolution / np.tan(np.radians(35.0))
    lowpass = (1 / np.sqrt(2)) * 2.0 / fx
    opts = lambda bg: RenderOptions(K=32, background=bg, lowpass_extent=lowpass, num_labels=2)
    evals = [orbit_camera(pelvis, 1.75, -180 + 360 * (i + 0.5) / cfg.eval_views, 10.0, 50.0, cfg.resolution)
             for i in range(cfg.eval_views)]
    base = _cloud(P, N, C, hidden, sigma, rng)
    with dr.suspend_grad():
        gt = [render(base, c, opts((1.0, 1.0, 1.0))) for c in evals]
        gt_rgb = [np.clip(o.numpy("rgb"), 0, 1) for o in gt]
        masks = [(o.numpy("labels")[..., 1] > 0.5 * np.maximum(o.numpy("alpha")[..., 0], 1e-6)) &
                 (o.numpy("alpha")[..., 0] > 0.5) for o in gt]
    cols = {"random": C.copy()}
    cols["random"][hidden] = rng.random((int(hidden.sum()), 3))
    tree = cKDTree(P[~hidden])
    cols["nearest"] = C.copy()
    cols["nearest"][hidden] = C[~hidden][tree.query(P[hidden])[1]]

    # SDS on the hidden colours only
    g = GuidanceConfig(prior="embedded", guidance_scale=cfg.guidance_scale,
                       cameras=SDSCameraConfig(resolution=cfg.resolution, canonical_prob=0.0))
    g.cameras.back.start = 0
    g.cameras.back.prob = cfg.zoom_prob
    if cfg.zoom_all_sides:
        g.cameras.back.azimuth = (-180.0, 180.0)
    sds = SDS(prior, g.guidance_scale, g.t_range, g.weighting, g.seed)
    sampler = SDSCameraSampler(g.cameras, pelvis, height)
    joints = openpose18(body.keypoint_labels, body.keypoints)
    cloud = _cloud(P, N, C, hidden, sigma, rng)
    sh = np.asarray(cloud.sh.numpy()).copy()
    sh[hidden, 0, :] = (cols["random"][hidden] - 0.5) / SH_C0
    sh_hidden = mi.TensorXf(sh[hidden].astype(np.float32))
    sh_fixed = mi.TensorXf(sh.astype(np.float32))
    idx = mi.UInt32(np.nonzero(hidden)[0].astype(np.uint32))
    m_adam, v_adam = np.zeros(sh[hidden].shape), np.zeros(sh[hidden].shape)
    history = []
    for it in range(cfg.iterations):
        dr.enable_grad(sh_hidden)
        flat = mi.Float(sh_fixed.array)
        k = dr.arange(mi.UInt32, dr.width(idx) * 3)
        dr.scatter(flat, sh_hidden.array, dr.gather(mi.UInt32, idx, k // 3) * 3 + k % 3)
        cloud.sh = mi.TensorXf(flat, sh.shape)
        views = sampler.sample(rng, cfg.batch, it)
        imgs = [render(cloud, v.camera, opts(tuple(float(c) for c in rng.random(3)))).rgb for v in views]
        sk = skeleton_batch(joints, [v.camera for v in views], prior.resolution)
        prompts = [f"{caption}, {v.direction} view" for v in views]

        @dr.wrap(source="drjit", target="torch")
        def term(*x):
            loss, _ = sds.loss(torch.stack(list(x)).permute(0, 3, 1, 2).clamp(0, 1), prompts, sk)
            return loss.reshape(1)

        dr.backward(mi.Float(term(*imgs).array))
        gr = np.asarray(dr.grad(sh_hidden).numpy())
        # Adam on the hidden SH coefficients
        new = adam_numpy(np.asarray(dr.detach(sh_hidden).numpy(), np.float64), gr, m_adam, v_adam, it + 1, cfg.lr,
                         eps=1e-8)
        sh_hidden = mi.TensorXf(new.astype(np.float32))
        history.append(float(np.linalg.norm(gr)))
        if progress and (it + 1) % 50 == 0:
            progress(f"  SDS inpainting: {it + 1}/{cfg.iterations} iterations, {time.perf_counter() - t0:.0f} s")
    cols["sds"] = C.copy()
    cols["sds"][hidden] = np.clip(np.asarray(sh_hidden.numpy())[:, 0, :] * SH_C0 + 0.5, 0, 1)

    from .clip_score import clip_path as _clip_path, CLIPScorer, NO_WEIGHTS
    cp = _clip_path(cfg.clip_path)
    scorer = CLIPScorer(cp) if cp is not None else None
    rows, images = {}, {}
    with dr.suspend_grad():
        for name, col in cols.items():
            cl = _cloud(P, N, col, hidden, sigma, rng)
            ps, ss, ims = [], [], []
            for c, ref, mk in zip(evals, gt_rgb, masks):
                im = np.clip(render(cl, c, opts((1.0, 1.0, 1.0))).numpy("rgb"), 0, 1)
                ps.append(psnr(im, ref, mk.astype(np.float64)[..., None]))
                ss.append(ssim(im, ref, mk.astype(np.float64)[..., None]))
                ims.append(im)
            rows[name] = {"psnr_hidden": float(np.mean(ps)), "ssim_hidden": float(np.mean(ss)),
                          "clip": float(np.mean(scorer.scores(ims, caption))) if scorer else NO_WEIGHTS}
            images[name] = ims
    result = {"config": asdict(cfg), "prior": prior.describe(), "caption": caption, "surfels": int(len(P)),
              "hidden_surfels": int(hidden.sum()), "conditions": rows, "sds_grad_norm": history,
              "seconds": time.perf_counter() - t0}
    if out is not None:
        from ..report import save_png, write_json
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        grid = [np.concatenate(gt_rgb, 1), np.concatenate([np.repeat(m[..., None], 3, -1).astype(float)
                                                           for m in masks], 1)]
        grid += [np.concatenate(images[k], 1) for k in ("random", "nearest", "sds")]
        save_png(out / "guidance_validation.png", np.concatenate(grid, 0))
        write_json(out / "guidance_validation.json", result)
    return result


def format_table(r: dict) -> str:
    lines = [f"SDS inpainting check on {r['config']['scene']} ({r['hidden_surfels']} of {r['surfels']} surfels "
             f"hidden by the outer garment; prior: {r['prior']}; caption \"{r['caption']}\")",
             f"  {'condition':<10} {'PSNR hidden (dB)':>17} {'SSIM hidden':>12}  CLIP score"]
    for k, v in r["conditions"].items():
        clip = v.get("clip", "")
        clip = f"{clip:.2f}" if isinstance(clip, float) else clip
        lines.append(f"  {k:<10} {v['psnr_hidden']:>17.2f} {v['ssim_hidden']:>12.4f}  {clip}")
    return "\n".join(lines)

