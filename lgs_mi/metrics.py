"""Image metrics (numpy): PSNR and SSIM (11×11 Gaussian, σ 1.5, as the LayerGS evaluation), full and masked."""
from __future__ import annotations

import numpy as np


def psnr(a, b, mask=None) -> float:
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2
    if mask is not None:
        m = np.broadcast_to(np.asarray(mask, np.float64), d.shape)
        mse = (d * m).sum() / max(m.sum(), 1e-12)
    else:
        mse = d.mean()
    return float(10 * np.log10(1.0 / max(mse, 1e-12)))


def ssim(a, b, mask=None) -> float:
    import mitsuba as mi

    from . import backend
    backend.init()
    from .losses.image import ssim_map
    a = np.asarray(a, np.float32)
    m = np.asarray(ssim_map(mi.TensorXf(a), mi.TensorXf(np.asarray(b, np.float32)))).reshape(a.shape)
    if mask is None:
        return float(m.mean())
    w = np.broadcast_to(np.asarray(mask, np.float64), m.shape)
    return float((m * w).sum() / max(w.sum(), 1e-12))
