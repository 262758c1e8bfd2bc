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


def _pair_shape(pred, target, what: str):
    H, W, C = _shape(pred)
    if tuple(target.shape) != (H, W, C):
        raise ValueError(f"{what}: shapes differ {tuple(pred.shape)} vs {tuple(target.shape)}")
    return H, W, C


def l1(pred, target, mask=None):
    H, W, C = _pair_shape(pred, target, "l1")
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
    # evaluated, or Dr.Jit re-indexes the first pass into the second's gathers: 121 gathers per element, not 22
    dr.eval(tmp)
    out = dr.zeros(mi.Float, H * W * C)
    for k in range(WINDOW):
        yy = py + (k - r)
        ok = (yy >= 0) & (yy < H)
        out += g[k] * dr.gather(mi.Float, tmp, mi.UInt32((dr.select(ok, yy, 0) * W + px) * C) + c, ok)
    return out


def _ssim_terms(x, y, H, W, C):
    """(μ_x, μ_y, A₁, A₂, B₁, B₂, S) of flat (H·W·C) images: S = A₁A₂/(B₁B₂) per pixel and channel."""
    mx, my = _blur(x, H, W, C), _blur(y, H, W, C)
    sxx = _blur(x * x, H, W, C) - mx * mx
    syy = _blur(y * y, H, W, C) - my * my
    sxy = _blur(x * y, H, W, C) - mx * my
    a1, a2 = 2 * mx * my + C1, 2 * sxy + C2
    b1, b2 = mx * mx + my * my + C1, sxx + syy + C2
    return mx, my, a1, a2, b1, b2, (a1 * a2) / (b1 * b2)


def ssim_map(pred, target):
    """Per-pixel, per-channel SSIM as a flat array (H·W·C)."""
    H, W, C = _pair_shape(pred, target, "ssim")
    return _ssim_terms(pred.array, target.array, H, W, C)[-1]


def dssim(pred, target, mask=None):
    """1 − mean SSIM (over the mask), differentiable in ``pred`` and ``target``.

    A custom operation (:class:`_DSSIM`) with the analytic gradient: taping :func:`ssim_map` would turn each of
    the 220 gathers per pixel into an atomic scatter-add in the backward pass (measured 3× the forward's cost,
    a third of a stage-1 iteration at 128²). With the blurred moments μ_x, E[x²], E[xy] of each pixel, S =
    A₁A₂/(B₁B₂) (A₁ = 2μ_xμ_y + C₁, A₂ = 2σ_xy + C₂, B₁ = μ_x² + μ_y² + C₁, B₂ = σ_x² + σ_y² + C₂) and
    a = ∂L/∂S per pixel,

        ∂L/∂x = G(a·∂S/∂μ_x) + 2x·G(a·∂S/∂E[x²]) + y·G(a·∂S/∂E[xy])
        ∂S/∂μ_x = 2S·(μ_y/A₁ − μ_y/A₂ − μ_x/B₁ + μ_x/B₂),  ∂S/∂E[x²] = −S/B₂,  ∂S/∂E[xy] = 2S/A₂

    where G is the same zero-padded Gaussian blur (its own adjoint: the window is symmetric). Checked against
    torch autograd and central differences in ``tests/test_losses.py``.
    """
    H, W, C = _pair_shape(pred, target, "ssim")
    m = None if mask is None else _broadcast_mask(mask, H, W, C)
    grad_y = dr.grad_enabled(target.array)
    return dr.custom(_DSSIM, pred.array, target.array, m, (H, W, C), grad_y)


def _evaluated(a):
    dr.eval(a)
    return a


class _DSSIM(dr.CustomOp):
    """1 − masked mean SSIM of flat (H·W·C) images with an analytic backward pass (see :func:`dssim`)."""

    def eval(self, x, y, m, shape, grad_y):
        H, W, C = self.shape = shape
        self.grad_y = grad_y
        self.x, self.y = x, y
        mx, my, a1, a2, b1, b2, S = _ssim_terms(_evaluated(x), _evaluated(y), H, W, C)
        self.m = m if m is not None else dr.full(mi.Float, 1.0, H * W * C)
        self.msum = dr.maximum(dr.sum(self.m), 1e-12)
        self.moments = mx, my, a1, a2, b1, b2, S
        dr.eval(mx, my, a1, a2, b1, b2, S, self.msum)
        return 1.0 - dr.sum(S * self.m) / self.msum

    def forward(self):
        raise NotImplementedError("dssim: forward-mode derivatives are not implemented (only reverse mode)")

    def backward(self):
        H, W, C = self.shape
        blur = lambda a: _blur(_evaluated(a), H, W, C)
        mx, my, a1, a2, b1, b2, S = self.moments
        a = -self.grad_out() * self.m / self.msum        # ∂L/∂S per pixel
        dexy = blur(a * 2 * S / a2)                       # G(a·∂S/∂E[xy])
        dsq = blur(a * (-S / b2))                         # G(a·∂S/∂E[x²]) = G(a·∂S/∂E[y²])
        self.set_grad_in("x", blur(a * 2 * S * (my / a1 - my / a2 - mx / b1 + mx / b2))
                         + 2 * self.x * dsq + self.y * dexy)
        if self.grad_y:
            self.set_grad_in("y", blur(a * 2 * S * (mx / a1 - mx / a2 - my / b1 + my / b2))
                             + 2 * self.y * dsq + self.x * dexy)

    def name(self):
        return "dssim"
