"""Draw ``docs/overview.png`` (the README's picture) from the output of ``lgs-mi demo --tryon``: input views → the
inner and outer layers → reposed and tried on. Every tile is a picture the demo wrote; nothing is retouched.

  .venv/bin/python docs/overview.py runs/demo [-o docs/overview.png]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from PIL import Image, ImageDraw

H = 150            # tile height, px


def _panel(path: Path, i: int, n: int) -> Image.Image:
    """Panel ``i`` of a strip of ``n`` equal panels (the demo's GT | ours | ... images), on white."""
    im = Image.open(path).convert("RGBA")
    w = im.width // n
    tile = im.crop((i * w, 0, (i + 1) * w, im.height))
    bg = Image.new("RGBA", tile.size, (255, 255, 255, 255))
    return Image.alpha_composite(bg, tile).convert("RGB")


def _fit(im: Image.Image, crop: bool = True) -> Image.Image:
    """Cropped to the subject (unless ``crop`` is off) and scaled to the tile height."""
    if crop:
        return _fit_same([im])[0]
    return im.resize((max(1, round(im.width * H / im.height)), H), Image.LANCZOS)


def _views(dataset: Path, azimuths=(20.0, 100.0, 180.0)) -> list:
    """Training images of the middle camera ring nearest the given azimuths (degrees, 0 = the subject's front)."""
    import json

    import numpy as np
    frames = [f for f in json.loads((dataset / "transforms.json").read_text())["frames"]
              if "train" in f["file_path"]]
    c = np.array([np.array(f["transform_matrix"])[:3, 3] for f in frames])
    mid = c[np.argmin(np.abs(c[:, 2] - np.median(c[:, 2]))), 2]
    ring = np.abs(c[:, 2] - mid) < 1e-3
    az = np.degrees(np.arctan2(c[:, 0], -c[:, 1]))
    pick = [int(np.argmin(np.where(ring, np.abs((az - a + 180) % 360 - 180), np.inf))) for a in azimuths]
    return [dataset / frames[i]["file_path"] for i in pick]


def _fit_same(tiles: list) -> list:
    """Crop equal-sized tiles to the union of their subjects' boxes, all at one scale."""
    boxes = [Image.eval(t.convert("L"), lambda v: 255 if v < 250 else 0).getbbox() for t in tiles]
    boxes = [b for b in boxes if b] or [(0, 0, tiles[0].width, tiles[0].height)]
    x0, y0 = min(b[0] for b in boxes), min(b[1] for b in boxes)
    x1, y1 = max(b[2] for b in boxes), max(b[3] for b in boxes)
    pad = max(2, (y1 - y0) // 20)
    box = (max(0, x0 - pad), max(0, y0 - pad), min(tiles[0].width, x1 + pad), min(tiles[0].height, y1 + pad))
    return [_fit(t.crop(box), crop=False) for t in tiles]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("demo", help="an 'lgs-mi demo --tryon' output folder")
    ap.add_argument("-o", "--out", default=str(Path(__file__).with_name("overview.png")))
    a = ap.parse_args(argv)
    d = Path(a.demo)
    n_views = len(list((d / "dataset" / "images").glob("train_*.png")))
    layer = sorted((d / "decompose" / "eval").glob("layers_test_*.png"))[0]
    groups = [
        (f"{n_views} input views (3 shown)", [_panel(v, 0, 1) for v in _views(d / "dataset")]),
        ("inner layer | outer layer", [_panel(layer, 1, 5), _panel(layer, 4, 5)]),
        ("reposed | tried on another body", [_panel(d / "repose" / "arms_raised" / "test_000.png", 1, 3),
                                             _panel(d / "tryon" / "arms_raised" / "test_000.png", 1, 3)]),
    ]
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
    canvas.save(a.out, optimize=True)
    print(f"wrote {a.out} ({canvas.width}x{canvas.height})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
