"""Draw ``docs/overview.png`` (the README's picture) from the output of ``lgs-mi demo --tryon`` with the strip the
demo puts at the top of its report (``lgs_mi.overview``): input views → the inner and outer layers → reposed and
tried on. Every tile is a picture the demo wrote; nothing is retouched.

  .venv/bin/python docs/overview.py runs/demo [-o docs/overview.png]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    from lgs_mi.overview import draw_overview
    ap = argparse.ArgumentParser()
    ap.add_argument("demo", help="an 'lgs-mi demo --tryon' output folder")
    ap.add_argument("-o", "--out", default=str(Path(__file__).with_name("overview.png")))
    a = ap.parse_args(argv)
    drawn = draw_overview(Path(a.demo), Path(a.out))
    if drawn is None:
        print(f"{a.demo}: no decomposition in this demo folder", file=sys.stderr)
        return 2
    from PIL import Image
    w, h = Image.open(drawn[0]).size
    print(f"wrote {drawn[0]} ({w}x{h})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
