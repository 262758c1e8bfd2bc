"""Held-out evaluation: the composite against the test images, and each layer alone against the dataset's GT
layer renders (``gt/body``: the inner layer including what the outer garment hides; ``gt/garment``).

All renders are exact (no margin proxies) over white, in the observed pose, from the held-out cameras, with
``render.SCORED_RAYS_PER_SIDE``² rays per pixel, averaged (``render.render_scored``), as the dataset box-filters
its own renders: with one ray the final layers of both 256² test runs scored 0.35–0.6 dB lower, stage 1 within
0.06 dB (docs/decomposition.md, "Held-out scores at 2 × 2 rays per pixel"). Each result records its
``rays_per_side``.

Regions of a held-out view, from its label mask and the GT inner-layer render:
- ``visible``: pixels the test view labels inner (body or inner garment), which the training views saw too;
- ``hidden``: pixels where the GT inner layer is present (alpha > 0.5) but the test view labels outer garment —
  the inner layer under the garment, which no training view saw (what stage 2 must complete).
PSNR / SSIM of a region are computed over its pixels (SSIM: the mean of the SSIM map there).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

WHITE = (1.0, 1.0, 1.0)
LABEL_OUTER = 2


def _scored(ctx, clouds, camera, **kw) -> tuple:
    from ..render import render_scored
    return render_scored(lambda cam: ctx.render(clouds, cam, WHITE, exact=True, **kw), camera)


def _gt_layer(ctx, view, which: str):
    """(rgb over white, alpha) of the GT layer render of a test view, at the view's resolution, or None."""
    from PIL import Image
    p = ctx.data_dir / "gt" / which / f"{view.name}.png"
    if not p.is_file():
        return None
    im = Image.open(p).convert("RGBA")
    if im.size != (view.camera.width, view.camera.height):
        im = im.resize((view.camera.width, view.camera.height), Image.BOX)
    a = np.asarray(im, np.float64) / 255.0
    return a[..., :3] * a[..., 3:] + (1 - a[..., 3:]), a[..., 3:]


def _scores(pred, gt, masks: dict) -> dict:
    from ..metrics import psnr, ssim
    out = {"psnr": psnr(pred, gt), "ssim": ssim(pred, gt)}
    for name, m in masks.items():
        if m.sum() >= 1:
            out[f"psnr_{name}"] = psnr(pred, gt, m)
            out[f"ssim_{name}"] = ssim(pred, gt, m)
    return out


def _mean(rows, keys=None) -> dict:
    keys = keys or sorted({k for r in rows for k, v in r.items() if isinstance(v, float)})
    return {k: float(np.mean([r[k] for r in rows if k in r])) for k in keys if any(k in r for r in rows)}


def evaluate_composite(ctx, clouds, out_dir: Path | None = None, deltas: dict | None = None) -> dict:
    """Composite of ``clouds`` (canonical) against every held-out image: PSNR / SSIM over the full image and
    inside the subject (alpha > 0.5). ``deltas``: test-time camera corrections per view name."""
    import drjit as dr
    import mitsuba as mi

    from ..report import save_png
    rows = []
    with dr.suspend_grad():
        for v in ctx.test:
            d = mi.Float(deltas[v.name].astype(np.float32)) if deltas else None
            pred, _ = _scored(ctx, clouds, v.camera, delta=d)
            gt = v.rgb * v.alpha + (1 - v.alpha)
            mask = (v.alpha > 0.5).astype(np.float64)
            rows.append({"view": v.name, **_scores(pred, gt, {"masked": mask})})
            if out_dir is not None:
                save_png(Path(out_dir) / f"{v.name}.png", np.concatenate([gt, pred, np.abs(gt - pred) * 4], 1))
    from ..render import SCORED_RAYS_PER_SIDE
    return {"mean": _mean(rows, ["psnr", "ssim", "psnr_masked", "ssim_masked"]), "views": rows,
            "rays_per_side": SCORED_RAYS_PER_SIDE}


def evaluate_layers(ctx, inner, outer=None, out_dir: Path | None = None, prefix: str = "") -> dict:
    """Each layer alone against the GT layer renders of the held-out views (module docstring): the inner layer
    vs ``gt/body`` over the whole image and in the visible / hidden regions; the outer layer vs ``gt/garment``
    with the IoU of its alpha (> 0.5) against the GT garment's. Views without GT layer renders are skipped; the
    result says how many were used."""
    import drjit as dr

    from ..report import save_png
    rows = []
    with dr.suspend_grad():
        for v in ctx.test:
            gb = _gt_layer(ctx, v, "body")
            if gb is None:
                continue
            row = {"view": v.name}
            pred, _ = _scored(ctx, inner, v.camera)
            inner_lab = (v.labels > 0) & (v.labels != LABEL_OUTER)
            hidden = (gb[1][..., 0] > 0.5) & (v.labels == LABEL_OUTER)
            s = _scores(pred, gb[0], {"visible": inner_lab[..., None].astype(float),
                                      "hidden": hidden[..., None].astype(float)})
            row.update({f"inner_{k}": val for k, val in s.items()})
            row["hidden_pixels"] = int(hidden.sum())
            tiles = [gb[0], pred, np.where(hidden[..., None], np.array([1.0, 0.2, 0.2]), gb[0] * 0.5 + 0.5)]
            gg = _gt_layer(ctx, v, "garment") if outer is not None else None
            if gg is not None:
                po, ao = _scored(ctx, outer, v.camera)
                s = _scores(po, gg[0], {})
                row.update({f"outer_{k}": val for k, val in s.items()})
                a_pred = ao[..., 0] > 0.5
                a_gt = gg[1][..., 0] > 0.5
                row["outer_iou"] = float((a_pred & a_gt).sum() / max((a_pred | a_gt).sum(), 1))
                tiles += [gg[0], po]
            rows.append(row)
            if out_dir is not None:
                save_png(Path(out_dir) / f"{prefix}{v.name}.png", np.concatenate(tiles, 1))
    if not rows:
        return {"views": 0}
    from ..render import SCORED_RAYS_PER_SIDE
    return {"views": len(rows), "mean": _mean(rows), "per_view": rows, "rays_per_side": SCORED_RAYS_PER_SIDE}
