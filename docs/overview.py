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


def _fit(im: Image.Image) -> Image.Image:
    bbox = Image.eval(im.convert("L"), lambda v: 255 if v < 250 else 0).getbbox() or (0, 0, im.width, im.height)
    x0, y0, x1, y1 = bbox
    pad = max(2, (y1 - y0) // 20)
    im = im.crop((max(0, x0 - pad), max(0, y0 - pad), min(im.width, x1 + pad), min(im.height, y1 + pad)))
    return im.resize((max(1, round(im.width * H / im.height)), H), Image.LANCZOS)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("demo", help="an 'lgs-mi demo --tryon' output folder")
    ap.add_argument("-o", "--out", default=str(Path(__file__).with_name("overview.png")))
    a = ap.parse_args(argv)
    d = Path(a.demo)
    views = sorted((d / "dataset" / "images").glob("train_*.png"))
    layer = sorted((d / "decompose" / "eval").glob("layers_test_*.png"))[1]
    groups = [
        (f"{len(views)} input views (3 shown)", [_panel(views[i * len(views) // 8], 0, 1) for i in (0, 1, 2)]),
        ("inner layer | outer layer", [_panel(layer, 1, 5), _panel(layer, 4, 5)]),
        ("reposed | tried on another body", [_panel(d / "repose" / "arms_raised" / "test_000.png", 1, 3),
                                             _panel(d / "tryon" / "arms_raised" / "test_000.png", 1, 3)]),
    ]
    tiles = [[_fit(t) for t in ts] for _, ts in groups]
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
