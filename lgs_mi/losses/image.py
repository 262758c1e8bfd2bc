"""Photometric losses: L1 and D-SSIM = 1 − SSIM (the 3DGS/2DGS convention: 0.8·L1 + 0.2·(1 − SSIM)).

SSIM uses the 11×11 Gaussian window with σ = 1.5 of Wang et al. (2004) and the 3DGS code, constants
C1 = 0.01², C2 = 0.03² (images in [0, 1]), zero padding at the border (as ``conv2d(padding=5)``), computed
per channel and averaged. The window is separable, so each local mean is two 11-tap passes of gathers.
"""
from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi

WINDOW = 11
SIGMA = 1.5
C1, C2 = 0.01 ** 2, 0.03 ** 2


def _gauss():
    g = [math.exp(-((i - WINDOW // 2) ** 2) / (2 * SIGMA ** 2)) for i in range(WINDOW)]
    s = sum(g)
    return [v / s for v in g]


def _shape(img):
    s = img.shape
    if len(s) != 3:
        raise ValueError(f"image losses expect (H, W, C) tensors, got shape {tuple(s)}")
    return s


def _masked_mean(x, mask, H, W, C):
    """Mean of a flat (H·W·C) array over the mask (H, W, 1) broadcast over channels."""
    if mask is None:
        return dr.mean(x)
    m = _broadcast_mask(mask, H, W, C)
    return dr.sum(x * m) / dr.maximum(dr.sum(m), 1e-12)


def _broadcast_mask(mask, H, W, C):
    if tuple(mask.shape) != (H, W, 1):
        raise ValueError(f"mask must have shape ({H}, {W}, 1), got {tuple(mask.shape)}")
    j = dr.arange(mi.UInt32, H * W * C)
    return dr.gather(mi.Float, mask.array, j // C)


def l1(pred, target, mask=None):
    H, W, C = _shape(pred)
    if tuple(target.shape) != (H, W, C):
        raise ValueError(f"l1: shapes differ {tuple(pred.shape)} vs {tuple(target.shape)}")
    return _masked_mean(dr.abs(pred.array - target.array), mask, H, W, C)


def _blur(x, H, W, C):
    """Separable 11×11 Gaussian of a flat (H, W, C) array, zero padding."""
    g = _gauss()
    j = dr.arange(mi.UInt32, H * W * C)
    c = j % C
    px = mi.Int32((j // C) % W)
    py = mi.Int32((j // C) // W)
    r = WINDOW // 2
    tmp = dr.zeros(mi.Float, H * W * C)
    for k in range(WINDOW):
        xx = px + (k - r)
        ok = (xx >= 0) & (xx < W)
        tmp += g[k] * dr.gather(mi.Float, x, mi.UInt32((py * W + dr.select(ok, xx, 0)) * C) + c, ok)
    out = dr.zeros(mi.Float, H * W * C)
    for k in range(WINDOW):
        yy = py + (k - r)
        ok = (yy >= 0) & (yy < H)
        out += g[k] * dr.gather(mi.Float, tmp, mi.UInt32((dr.select(ok, yy, 0) * W + px) * C) + c, ok)
    return out


def ssim_map(pred, target):
    """Per-pixel, per-channel SSIM as a flat array (H·W·C)."""
    H, W, C = _shape(pred)
    if tuple(target.shape) != (H, W, C):
        raise ValueError(f"ssim: shapes differ {tuple(pred.shape)} vs {tuple(target.shape)}")
    x, y = pred.array, target.array
    mx, my = _blur(x, H, W, C), _blur(y, H, W, C)
    sxx = _blur(x * x, H, W, C) - mx * mx
    syy = _blur(y * y, H, W, C) - my * my
    sxy = _blur(x * y, H, W, C) - mx * my
    return ((2 * mx * my + C1) * (2 * sxy + C2)) / ((mx * mx + my * my + C1) * (sxx + syy + C2))


def dssim(pred, target, mask=None):
    """1 − mean SSIM (over the mask)."""
    H, W, C = _shape(pred)
    return 1.0 - _masked_mean(ssim_map(pred, target), mask, H, W, C)
