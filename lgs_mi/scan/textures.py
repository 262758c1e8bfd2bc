"""Procedural garment and skin colours, evaluated in the body's rest space and baked into UV textures."""
from __future__ import annotations

import numpy as np

PATTERNS = ("solid", "stripes", "checks", "knit", "print")


def srgb_to_linear(c):
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def parse_color(c) -> np.ndarray:
    """'#rrggbb' or [r, g, b] (sRGB, 0..1 or 0..255) → linear RGB."""
    if isinstance(c, str):
        s = c.lstrip("#")
        if len(s) != 6:
            raise ValueError(f"colour {c!r}: expected '#rrggbb'")
        v = np.array([int(s[i:i + 2], 16) for i in (0, 2, 4)]) / 255.0
    else:
        v = np.asarray(c, dtype=np.float64)
        if v.shape != (3,):
            raise ValueError(f"colour {c!r}: expected 3 values")
        if v.max() > 1:
            v = v / 255.0
    return srgb_to_linear(np.clip(v, 0, 1))


def _text_mask(text: str, size=(256, 96)) -> np.ndarray:
    from PIL import Image, ImageDraw, ImageFont
    img = Image.new("L", size, 0)
    d = ImageDraw.Draw(img)
    try:
        font = ImageFont.load_default(size=int(size[1] * 0.7))
    except TypeError:  # older Pillow
        font = ImageFont.load_default()
    box = d.textbbox((0, 0), text, font=font)
    x = (size[0] - (box[2] - box[0])) / 2 - box[0]
    y = (size[1] - (box[3] - box[1])) / 2 - box[1]
    d.text((x, y), text, fill=255, font=font)
    # a ring logo beside the text
    return np.asarray(img, dtype=np.float64) / 255.0


def pattern_colors(p: np.ndarray, n: np.ndarray, spec: dict, chest: np.ndarray | None = None) -> np.ndarray:
    """Linear RGB at rest-space points ``p`` with normals ``n`` for a texture spec
    ``{pattern, color, color2, period, text}``."""
    pat = spec.get("pattern", "solid")
    if pat not in PATTERNS:
        raise ValueError(f"unknown texture pattern {pat!r}; known: {list(PATTERNS)}")
    c1 = parse_color(spec.get("color", "#3060a0"))
    c2 = parse_color(spec.get("color2", "#f0f0f0"))
    period = float(spec.get("period", 0.04))
    if period <= 0:
        raise ValueError("texture period must be > 0")
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    if pat == "solid":
        t = np.zeros(len(p))
    elif pat == "stripes":
        t = (np.floor(z / period) % 2).astype(float)
    elif pat == "checks":
        t = ((np.floor(x / period) + np.floor(z / period) + np.floor(y / period)) % 2).astype(float)
    elif pat == "knit":
        # rows of V-shaped stitches: a chevron in (x, z) at the stitch scale, with a darker gap between rows
        sx = period / 4
        u = np.abs(((x + y) / sx) % 2 - 1)
        row = (z / (sx * 1.2) + u * 0.5) % 1.0
        t = 0.35 * (row < 0.25) + 0.25 * (np.abs(np.sin(np.pi * (x - y) / sx)) < 0.2)
    else:  # print: text on the chest front over the base colour
        t = np.zeros(len(p))
        if chest is not None:
            text = str(spec.get("text", "LGS-MI"))
            mask = _text_mask(text)
            w = float(spec.get("print_width", 0.12))
            h = w * mask.shape[0] / mask.shape[1]
            u = (x - chest[0]) / w + 0.5
            v = 0.5 - (z - chest[2]) / h
            front = (n[:, 1] < -0.5) & (y < chest[1] + 0.05)
            inside = front & (u >= 0) & (u < 1) & (v >= 0) & (v < 1)
            iu = np.clip((u * mask.shape[1]).astype(int), 0, mask.shape[1] - 1)
            iv = np.clip((v * mask.shape[0]).astype(int), 0, mask.shape[0] - 1)
            t = np.where(inside, mask[iv, iu], 0.0)
    t = np.clip(t, 0, 1)[:, None]
    return (1 - t) * c1 + t * c2


def skin_colors(p: np.ndarray, tone: float, seed: int = 0) -> np.ndarray:
    """Procedural skin: ``tone`` 0 (light) … 1 (dark), with mild low-frequency variation (±4 %)."""
    if not 0 <= tone <= 1:
        raise ValueError(f"skin tone must lie in [0, 1], got {tone}")
    light, dark = srgb_to_linear([0.94, 0.78, 0.67]), srgb_to_linear([0.36, 0.23, 0.16])
    base = (1 - tone) * light + tone * dark
    rng = np.random.default_rng(seed)
    k = rng.normal(0, 6.0, (4, 3))
    ph = rng.uniform(0, 2 * np.pi, 4)
    var = sum(np.sin(p @ k[i] + ph[i]) for i in range(4)) / 4
    return np.clip(base[None] * (1 + 0.04 * var[:, None]), 0, 1)


def bake_texture(rest_positions: np.ndarray, normals: np.ndarray, uv: np.ndarray, faces: np.ndarray,
                 face_uv: np.ndarray, color_fn, size: int = 1024) -> np.ndarray:
    """Bake ``color_fn(points, normals)`` into a (size, size, 3) texture over the mesh's UV charts.

    Texels are located in their UV triangle by ray casting against the UV layout laid out as a flat Mitsuba
    mesh, then the rest-space point and normal are interpolated from the barycentrics. Texels outside every
    chart are filled from their neighbours (a few dilation passes) so bilinear lookups at seams stay clean.
    """
    import drjit as dr
    import mitsuba as mi

    from .. import backend
    backend.init()
    uvf = np.asarray(uv)[np.asarray(face_uv)]          # (F,3,2) corner uvs
    F = len(faces)
    verts = np.concatenate([uvf.reshape(-1, 2), np.zeros((3 * F, 1))], 1)
    mesh = mi.Mesh("uv", 3 * F, F, has_vertex_normals=False, has_vertex_texcoords=False)
    prm = mi.traverse(mesh)
    prm["vertex_positions"] = mi.Float(verts.astype(np.float32).ravel())
    prm["faces"] = mi.UInt32(np.arange(3 * F, dtype=np.uint32))
    prm.update()
    scene = mi.load_dict({"type": "scene", "uv": mesh})
    j = dr.arange(mi.UInt32, size * size)
    u = (mi.Float(j % size) + 0.5) / size
    v = 1.0 - (mi.Float(j // size) + 0.5) / size       # row 0 is the top (v = 1)
    ray = mi.Ray3f(mi.Point3f(u, v, 1.0), mi.Vector3f(0, 0, -1))
    pi = scene.ray_intersect_preliminary(ray)
    hit = np.asarray(pi.is_valid())
    prim = np.asarray(pi.prim_index)[hit]
    b1, b2 = np.asarray(pi.prim_uv.x)[hit], np.asarray(pi.prim_uv.y)[hit]
    bary = np.stack([1 - b1 - b2, b1, b2], 1)
    fv = np.asarray(faces)[prim]
    pts = np.einsum("nk,nkd->nd", bary, rest_positions[fv])
    nrm = np.einsum("nk,nkd->nd", bary, normals[fv])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    tex = np.zeros((size * size, 3))
    tex[hit] = color_fn(pts, nrm)
    tex = tex.reshape(size, size, 3)
    filled = hit.reshape(size, size)
    for _ in range(4):  # dilate charts by 4 texels
        if filled.all():
            break
        acc = np.zeros_like(tex)
        cnt = np.zeros(filled.shape)
        for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            m = np.roll(filled, (dy, dx), (0, 1))
            acc += np.roll(tex, (dy, dx), (0, 1)) * m[..., None]
            cnt += m
        grow = ~filled & (cnt > 0)
        tex[grow] = acc[grow] / cnt[grow][:, None]
        filled = filled | grow
    return tex
