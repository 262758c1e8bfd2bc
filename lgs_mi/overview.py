"""The demo's overview strip: input views → the inner and outer layers → reposed (and tried on), one row of tiles
cut from pictures the demo wrote (nothing retouched). ``lgs-mi demo`` puts it at the top of its report;
``docs/overview.py`` draws the README's picture with it."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .geometry import azimuth_deg

H = 150            # tile height, px
# the panels of the pictures the strip cuts from: the layers step's tiles (``pipeline.layers``, RUN/eval/layers_*.png)
# and a reposed view (``pipeline.repose``, OUT/<pose>/test_NNN.png)
LAYER_PANELS = ("gt inner", "inner", "hidden region", "gt garment", "outer")
POSE_PANELS = ("gt", "ours", "error")


def _panel(path: Path, i: int, n: int):
    """Panel ``i`` of a strip of ``n`` equal panels (the demo's GT | ours | ... images), on white."""
    from PIL import Image
    im = Image.open(path).convert("RGBA")
    w = im.width // n
    tile = im.crop((i * w, 0, (i + 1) * w, im.height))
    bg = Image.new("RGBA", tile.size, (255, 255, 255, 255))
    return Image.alpha_composite(bg, tile).convert("RGB")


def _fit(im, crop: bool = True):
    """Cropped to the subject (unless ``crop`` is off) and scaled to the tile height."""
    from PIL import Image
    if crop:
        return _fit_same([im])[0]
    return im.resize((max(1, round(im.width * H / im.height)), H), Image.LANCZOS)


def _fit_same(tiles: list) -> list:
    """Crop equal-sized tiles to the union of their subjects' boxes, all at one scale."""
    from PIL import Image
    boxes = [Image.eval(t.convert("L"), lambda v: 255 if v < 250 else 0).getbbox() for t in tiles]
    boxes = [b for b in boxes if b] or [(0, 0, tiles[0].width, tiles[0].height)]
    x0, y0 = min(b[0] for b in boxes), min(b[1] for b in boxes)
    x1, y1 = max(b[2] for b in boxes), max(b[3] for b in boxes)
    pad = max(2, (y1 - y0) // 20)
    box = (max(0, x0 - pad), max(0, y0 - pad), min(tiles[0].width, x1 + pad), min(tiles[0].height, y1 + pad))
    return [_fit(t.crop(box), crop=False) for t in tiles]


def _views(dataset: Path, azimuths=(20.0, 100.0, 180.0)) -> list:
    """Training images of the middle camera ring nearest the given azimuths (degrees, 0 = the subject's front)."""
    frames = [f for f in json.loads((dataset / "transforms.json").read_text())["frames"]
              if "train" in f["file_path"]]
    c = np.array([np.array(f["transform_matrix"])[:3, 3] for f in frames])
    mid = c[np.argmin(np.abs(c[:, 2] - np.median(c[:, 2]))), 2]
    ring = np.abs(c[:, 2] - mid) < 1e-3
    az = azimuth_deg(c - c[ring].mean(0))   # a ring's cameras are spaced evenly around the subject
    pick = [int(np.argmin(np.where(ring, np.abs((az - a + 180) % 360 - 180), np.inf))) for a in azimuths]
    return [dataset / frames[i]["file_path"] for i in pick]


def draw_overview(demo: Path, out: Path, pose: str | None = "arms_raised", tryon: bool = True):
    """The strip of an ``lgs-mi demo`` folder written to ``out`` (PNG): (path, caption), or None when the folder
    holds no decomposition. The last group shows the repose in ``pose`` (None: no repose group) and, with ``tryon``,
    the try-on in it, where those pictures exist."""
    from PIL import Image, ImageDraw
    demo = Path(demo)
    n_views = len(list((demo / "dataset" / "images").glob("train_*.png")))
    layers = sorted((demo / "decompose" / "eval").glob("layers_test_*.png"))
    if not n_views or not layers:
        return None
    groups = [(f"{n_views} input views (3 shown)", [_panel(v, 0, 1) for v in _views(demo / "dataset")]),
              ("inner layer | outer layer", [_panel(layers[0], LAYER_PANELS.index("inner"), len(LAYER_PANELS)),
                                             _panel(layers[0], LAYER_PANELS.index("outer"), len(LAYER_PANELS))])]
    wanted = [] if pose is None else [(demo / "repose" / pose / "test_000.png", "reposed")] + (
        [(demo / "tryon" / pose / "test_000.png", "tried on another body")] if tryon else [])
    posed = [(p, name) for p, name in wanted if p.is_file()]
    if posed:
        groups.append((" | ".join(name for _, name in posed),
                       [_panel(p, POSE_PANELS.index("ours"), len(POSE_PANELS)) for p, _ in posed]))
    tiles = [_fit_same(ts) if g == 1 else [_fit(t) for t in ts] for g, (_, ts) in enumerate(groups)]
    gap, arrow, top = 6, 40, 22
    width = sum(sum(t.width for t in ts) + gap * (len(ts) - 1) for ts in tiles) + arrow * (len(tiles) - 1) + 2 * gap
    canvas = Image.new("RGB", (width, H + top + gap), "white")
    draw = ImageDraw.Draw(canvas)
    x = gap
    for g, ((label, _), ts) in enumerate(zip(groups, tiles)):
        x0 = x
        for t in ts:
            canvas.paste(t, (x, top))
            x += t.width + gap
        draw.text((x0, 4), label, fill=(40, 40, 40))
        x -= gap
        if g < len(tiles) - 1:
            y = top + H // 2
            draw.line((x + 8, y, x + arrow - 8, y), fill=(90, 90, 90), width=3)
            draw.polygon([(x + arrow - 8, y - 6), (x + arrow - 8, y + 6), (x + arrow - 1, y)], fill=(90, 90, 90))
            x += arrow
    out = Path(out)
    canvas.save(out, optimize=True)
    return out, " → ".join(label.split(" (")[0] for label, _ in groups)
