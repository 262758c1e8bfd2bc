"""Run reports: images of render outputs and a self-contained HTML page with tables and pictures."""
from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

LAYER_COLOURS = np.array([[0.85, 0.2, 0.2], [0.2, 0.75, 0.25], [0.2, 0.35, 0.9], [0.9, 0.8, 0.2]])


def save_png(path, img) -> None:
    from PIL import Image
    a = np.asarray(img, dtype=np.float64)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    a = (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(a).save(path)


def depth_image(depth, alpha=None):
    import matplotlib
    d = np.asarray(depth)[..., 0]
    m = d > 0 if alpha is None else np.asarray(alpha)[..., 0] > 0.05
    if not m.any():
        return np.zeros(d.shape + (3,))
    lo, hi = np.percentile(d[m], [1, 99])
    x = np.clip((d - lo) / max(hi - lo, 1e-9), 0, 1)
    rgb = matplotlib.colormaps["viridis"](1 - x)[..., :3]
    return np.where(m[..., None], rgb, 1.0)


def normal_image(normal, alpha):
    n = np.asarray(normal)
    a = np.asarray(alpha)
    nn = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    return np.where(a > 0.05, 0.5 * (nn + 1), 1.0)


def label_image(labels):
    lab = np.asarray(labels)
    cols = LAYER_COLOURS[np.arange(lab.shape[-1]) % len(LAYER_COLOURS)]
    rest = 1 - lab.sum(-1, keepdims=True)
    return np.clip(lab @ cols + rest * 1.0, 0, 1)


def output_images(out, prefix: Path) -> dict:
    """Write rgb / depth / normal / labels PNGs of a RenderOutput; returns {name: path}."""
    a = out.numpy("alpha")
    imgs = {"rgb": out.numpy("rgb"), "depth": depth_image(out.numpy("depth"), a),
            "normal": normal_image(out.numpy("normal"), a), "labels": label_image(out.numpy("labels"))}
    paths = {}
    for k, v in imgs.items():
        p = Path(f"{prefix}_{k}.png")
        save_png(p, v)
        paths[k] = p
    return paths


class HtmlReport:
    def __init__(self, title: str):
        self.title = title
        self.parts: list[str] = []

    def h2(self, text):
        self.parts.append(f"<h2>{html.escape(text)}</h2>")

    def p(self, text):
        self.parts.append(f"<p>{html.escape(text)}</p>")

    def pre(self, text):
        self.parts.append(f"<pre>{html.escape(text)}</pre>")

    def table(self, header, rows):
        h = "".join(f"<th>{html.escape(str(c))}</th>" for c in header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(c))}</td>" for c in r) + "</tr>" for r in rows)
        self.parts.append(f"<table><tr>{h}</tr>{body}</table>")

    def images(self, paths, base: Path, captions=None, width=200):
        cells = []
        for i, p in enumerate(paths):
            cap = html.escape(captions[i]) if captions else ""
            rel = Path(p).relative_to(base)
            cells.append(f"<figure><img src='{rel}' width={width}><figcaption>{cap}</figcaption></figure>")
        self.parts.append("<div class='row'>" + "".join(cells) + "</div>")

    def insert(self, index: int, other: "HtmlReport") -> None:
        """``other``'s parts placed before this report's part ``index`` (0: right under the title)."""
        self.parts[index:index] = other.parts

    def write(self, path) -> None:
        css = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto}table{border-collapse:collapse}"
               "td,th{border:1px solid #ccc;padding:2px 8px;font-size:90%}figure{display:inline-block;margin:4px}"
               "figcaption{font-size:80%;text-align:center}.row{display:flex;flex-wrap:wrap}")
        doc = (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(self.title)}</title>"
               f"<style>{css}</style></head><body><h1>{html.escape(self.title)}</h1>{''.join(self.parts)}</body></html>")
        Path(path).write_text(doc)


def _fmt(c):
    if isinstance(c, float):
        return f"{c:.3g}"
    return str(c)


def write_json(path, data) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=_json_default))
    tmp.replace(path)


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))


class _LogLines:
    """A file for tqdm in a log: each refresh becomes one line instead of a carriage-return overwrite."""

    def __init__(self, f):
        self.f = f

    def write(self, s):
        s = s.replace("\r", "").strip()
        if s:
            self.f.write(s + "\n")

    def flush(self):
        self.f.flush()


def progress_bar(total: int, initial: int = 0, desc: str = "train", unit: str = "it"):
    """A tqdm bar on stderr: live on a terminal; in a log (not a tty) one line about every 30 s."""
    import sys

    from tqdm import tqdm
    tty = sys.stderr.isatty()
    return tqdm(total=total, initial=initial, desc=f"  {desc}", unit=unit,
                file=sys.stderr if tty else _LogLines(sys.stderr), dynamic_ncols=tty,
                mininterval=0.2 if tty else 30.0, leave=True, ascii=not tty)
