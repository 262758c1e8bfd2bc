"""Training images for the embedded prior, rendered by the project with Mitsuba (``lgs-mi prior render-data``).

Each subject is a random realistic Anny adult (``random_adult``: gender, age, build, height, proportions), a
random skin tone, a pose (the canonical pose, the SDS pose — arms lowered — or a random plausible pose, a third
each, because SDS renders the canonical and the SDS pose), and clothes:

- ``inner`` subjects (2/3) wear the inner-layer vocabulary: a tank top or nothing on top, trousers or shorts, plain
  colours from a named palette; captions in the paper's style, e.g. "a photo of a man wearing pants and a white
  tank top";
- ``outer`` subjects (1/3) add a t-shirt, long-sleeve shirt or sweater (solid, stripes, checks or knit) for the
  whole-subject prompts, e.g. "a photo of a woman wearing a red shirt and blue shorts".

Every subject is seen from ``views`` SDS cameras (:class:`SDSCameraSampler`, so zoom-ins too), each caption gets
the direction suffix of its azimuth, and the OpenPose-18 skeleton of the posed keypoints is drawn for the same
camera (face points hidden from behind). Images are stored as RGBA so training composites them over random
backgrounds, as SDS renders are. Output: ``shard_NNN.npz`` (rgba, skeleton uint8) + ``captions.json``.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

PALETTE = {"white": "#f2f2f2", "black": "#1c1c1c", "grey": "#8a8a8a", "blue": "#2f55a4", "navy": "#1f2a48",
           "red": "#b3262b", "green": "#3f7d3a", "yellow": "#e0c03a", "brown": "#6b4a2f", "beige": "#d8c6a0",
           "pink": "#e08aa8", "purple": "#6a3d8f", "orange": "#e07a2a"}
TOPS = {"tshirt": "shirt", "longsleeve": "long-sleeve shirt", "sweater": "sweater"}
BOTTOMS = {"trousers": "pants", "shorts": "shorts"}
SDS_POSE = {"upperarm01.L": [0, -25, 0], "upperarm01.R": [0, 25, 0]}   # recipe: arms down 25° (SDS pose)


def sample_subject(rng: np.random.Generator, index: int) -> dict:
    """A scene spec (``scan.layered`` format) plus its caption parts."""
    from ..body.phenotype import random_adult
    ph = random_adult(rng)
    gender = "woman" if ph["gender"] > 0.5 else "man"
    r = rng.random()
    pose = "canonical" if r < 1 / 3 else (SDS_POSE if r < 2 / 3 else f"random-{int(rng.integers(1 << 30))}")
    colours = list(PALETTE)
    bottom = str(rng.choice(list(BOTTOMS)))
    bcol = str(rng.choice(colours))
    garments = [{"kind": bottom, "texture": {"pattern": "solid", "color": PALETTE[bcol]}}]
    outer = rng.random() < 1 / 3
    if outer:
        top = str(rng.choice(list(TOPS)))
        tcol, tcol2 = rng.choice(colours, 2, replace=False)
        pat = str(rng.choice(["solid", "solid", "stripes", "checks", "knit"]))
        garments.append({"kind": top, "texture": {"pattern": pat, "color": PALETTE[str(tcol)],
                                                  "color2": PALETTE[str(tcol2)]}})
        what = f"a {tcol} {'striped ' if pat == 'stripes' else ''}{TOPS[top]} and {bcol} {BOTTOMS[bottom]}"
    elif rng.random() < 0.85:
        tcol = str(rng.choice(colours))
        garments.append({"kind": "tanktop", "texture": {"pattern": "solid", "color": PALETTE[tcol]}})
        what = f"{bcol} {BOTTOMS[bottom]} and a {tcol} tank top"
    else:
        what = f"{bcol} {BOTTOMS[bottom]}"
    caption = f"a photo of a {gender} wearing {what}"
    spec = {"name": f"prior_{index:05d}", "seed": int(rng.integers(1 << 30)),
            "subject": {"phenotype": ph, "pose": pose, "skin_tone": float(rng.uniform(0.05, 0.95))},
            "garments": garments}
    return {"spec": spec, "caption": caption, "outer": bool(outer), "gender": gender}


def colour_name(hex_colour: str) -> str:
    """The PALETTE name nearest to a ``#rrggbb`` colour (RGB distance)."""
    h = str(hex_colour).lstrip("#")
    rgb = np.array([int(h[i:i + 2], 16) for i in (0, 2, 4)], float)
    pal = {k: np.array([int(v[i:i + 2], 16) for i in (1, 3, 5)], float) for k, v in PALETTE.items()}
    return min(pal, key=lambda k: float(((pal[k] - rgb) ** 2).sum()))


def caption_for_spec(spec: dict, gender: str, layer: str = "outer") -> str:
    """A scene spec's caption in the vocabulary the embedded prior was trained on: the garments of the inner layer
    (``layer='inner'``, e.g. "a photo of a man wearing navy pants and a white tank top") or of the whole subject
    (``'outer'``, e.g. "a photo of a man wearing a red shirt and navy pants"). Garment kinds outside that
    vocabulary are named by their kind."""
    from ..scan.garments import KINDS
    tops, bottoms = [], []
    for g in spec.get("garments", []):
        kind = g.get("kind", "")
        where = KINDS[kind][0] if kind in KINDS else "outer"
        if layer == "inner" and where != "inner":
            continue
        col = g.get("texture", {}).get("color")
        cname = f"{colour_name(col)} " if isinstance(col, str) and col.startswith("#") else ""
        striped = "striped " if g.get("texture", {}).get("pattern") == "stripes" else ""
        if kind in BOTTOMS:
            bottoms.append(f"{cname}{BOTTOMS[kind]}")
        elif kind == "tanktop":
            tops.append(f"a {cname}tank top")
        else:
            tops.append(f"a {cname}{striped}{TOPS.get(kind, kind)}")
    what = " and ".join(tops + bottoms) if layer == "outer" else " and ".join(bottoms + tops)
    return f"a photo of a {gender} wearing {what}" if what else f"a photo of a {gender}"


def hide_back_face(joints, camera) -> np.ndarray:
    """Mask of OpenPose joints to draw: from behind, the nose, eyes and ears are left out when they are farther
    from the camera than the neck (the recipe's back-view handling)."""
    from ..body.keypoints import OPENPOSE18
    _, z = camera.project(joints)
    keep = np.ones(len(joints), bool)
    neck = z[OPENPOSE18.index("neck")]
    for i, n in enumerate(OPENPOSE18):
        if n in ("nose", "right_eye", "left_eye", "right_ear", "left_ear") and z[i] > neck:
            keep[i] = False
    return keep


def render_subject(subject: dict, views: int, rng, resolution: int = 64, texture_size: int = 128) -> dict:
    from ..body.keypoints import openpose18, skeleton_image
    from ..dataset.mitsuba_gt import GTScene
    from ..dataset.writer import linear_to_srgb
    from ..scan.layered import build_scan
    from .cameras import SDSCameraSampler
    from .config import SDSCameraConfig
    scan = build_scan(subject["spec"], texture_size=texture_size)
    inst = scan.body_instance
    joints = openpose18(inst.keypoint_labels, inst.keypoints)
    kp = dict(zip(inst.keypoint_labels, inst.keypoints))
    pelvis = 0.5 * (kp["left_hip"] + kp["right_hip"])
    height = float(np.ptp(inst.vertices[:, 2]))
    cfg = SDSCameraConfig(resolution=resolution)
    cfg.back.start = 0
    sampler = SDSCameraSampler(cfg, pelvis, height)
    scene = GTScene(scan.meshes())
    rgba, skel, caps = [], [], []
    for v in sampler.sample(rng, views):
        gv = scene.render(v.camera, spp_side=2)
        rgb = np.clip(linear_to_srgb(gv.rgb), 0, 1)
        rgba.append(np.concatenate([rgb, gv.alpha[..., None]], -1))
        keep = hide_back_face(joints, v.camera)
        skel.append(skeleton_image(np.where(keep[:, None], joints, np.nan), v.camera))
        caps.append(f"{subject['caption']}, {v.direction} view")
    return {"rgba": (np.stack(rgba) * 255 + 0.5).astype(np.uint8), "skeleton": np.stack(skel), "captions": caps}


def render_prior_data(out, subjects: int = 400, views: int = 8, resolution: int = 64, seed: int = 0,
                      shard_size: int = 50, progress=print) -> dict:
    """Render ``subjects × views`` images into ``out`` (resumable: finished shards are kept)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta_path = out / "captions.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    want = {"subjects": subjects, "views": views, "resolution": resolution, "seed": seed, "shard_size": shard_size}
    if meta and meta.get("settings") != want:
        raise ValueError(f"{out}: holds prior data made with other settings ({meta.get('settings')}); "
                         f"use another folder")
    meta.setdefault("settings", want)
    meta.setdefault("shards", {})
    t0 = time.perf_counter()
    n_shards = (subjects + shard_size - 1) // shard_size
    for s in range(n_shards):
        name = f"shard_{s:03d}.npz"
        if name in meta["shards"] and (out / name).is_file():
            continue
        rgba, skel, caps = [], [], []
        for i in range(s * shard_size, min(subjects, (s + 1) * shard_size)):
            rng = np.random.default_rng([seed, i])
            subj = sample_subject(rng, i)
            r = render_subject(subj, views, rng, resolution)
            rgba.append(r["rgba"])
            skel.append(r["skeleton"])
            caps += r["captions"]
        tmp = out / f"{name}.tmp.npz"
        np.savez_compressed(tmp, rgba=np.concatenate(rgba), skeleton=np.concatenate(skel))
        tmp.replace(out / name)
        meta["shards"][name] = caps
        meta_path.write_text(json.dumps(meta))
        progress(f"  prior data: shard {s + 1}/{n_shards} ({len(caps)} images) {time.perf_counter() - t0:.0f} s")
    return meta


def load_prior_data(folder) -> tuple:
    """(rgba uint8 (N,R,R,4), skeleton uint8 (N,R,R,3), captions list) from a render-data folder."""
    folder = Path(folder)
    meta_path = folder / "captions.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{folder}: no captions.json; run `lgs-mi prior render-data -o {folder}` first")
    meta = json.loads(meta_path.read_text())
    rgba, skel, caps = [], [], []
    for name, c in sorted(meta["shards"].items()):
        d = np.load(folder / name)
        rgba.append(d["rgba"])
        skel.append(d["skeleton"])
        caps += c
    return np.concatenate(rgba), np.concatenate(skel), caps
