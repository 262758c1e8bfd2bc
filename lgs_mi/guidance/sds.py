"""Score distillation sampling (Poole et al. 2022, DreamFusion) against any diffusion prior.

A prior is anything with the :class:`Prior` interface: an input size, ``alphas_cumprod`` of its noise schedule, an
``encode`` from images in [0, 1] to the space it denoises (latents for Stable Diffusion, the images themselves for
the pixel-space embedded prior), a text-conditioning cache and a noise predictor that returns the unconditional
and the conditional prediction. :class:`SDS` turns a batch of rendered images into a scalar whose gradient with
respect to the images is the SDS gradient carried back through ``encode``:

    x_t = √ᾱ_t x₀ + √(1 − ᾱ_t) ε,   ε̂ = ε_u + s (ε_c − ε_u),   g = w(t) (ε̂ − ε)   (no gradient through ε̂),
    loss = Σ g · x₀   so   ∂loss/∂x₀ = g,   ∂loss/∂image = (∂x₀/∂image)ᵀ g.

As in the recipe: t ~ U{⌈t_lo·T⌉, ⌊t_hi·T⌋} per image, w(t) = √ᾱ_t (1 − ᾱ_t), a generator with a fixed seed
for t and ε. Unlike the recipe, NaN/inf gradients are not set to 0: a prior that predicts them stops the run (the
trainer's NaN stop names the ``sds`` term), and an SDS gradient of exactly zero stops it too — both mean weights
that cannot guide, and a run that went on would report guidance it never had.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class Prior:
    """Interface of a diffusion prior for SDS (subclasses: StableDiffusionPrior, EmbeddedPrior)."""
    name: str = "prior"
    resolution: int = 64            # the image size ``encode`` expects
    alphas_cumprod = None           # torch (T,) float32

    def encode(self, images):       # (B,3,R,R) in [0,1] → x₀, differentiable
        raise NotImplementedError

    def text(self, prompts: list, negative: str):   # → conditioning for ``eps``
        raise NotImplementedError

    def eps(self, x_t, t, text, control, x0=None):  # → (ε_uncond, ε_cond), no gradient needed
        raise NotImplementedError

    def describe(self) -> str:
        return self.name


@dataclass
class SDSStep:
    t: np.ndarray           # timesteps per image
    w: np.ndarray           # w(t) per image
    grad_norm: float        # |g| over the batch (before the stage weight)


class SDS:
    """SDS loss for a prior. ``loss(images, prompts, control)`` → (torch scalar, SDSStep)."""

    def __init__(self, prior: Prior, guidance_scale: float = 12.0, t_range=(0.02, 0.98), weighting: str = "sds",
                 seed: int = 99, negative_prompt: str = ""):
        import torch
        self.prior, self.scale, self.weighting = prior, float(guidance_scale), weighting
        T = len(prior.alphas_cumprod)
        self.t_min, self.t_max = int(np.ceil(t_range[0] * T)), int(np.floor(t_range[1] * T))
        self.negative = negative_prompt
        self.gen = torch.Generator().manual_seed(int(seed))
        self._text: dict = {}

    def weight(self, t):
        a = self.prior.alphas_cumprod[t]
        if self.weighting == "uniform":
            return a * 0 + 1
        return a.sqrt() * (1 - a)

    def _cond(self, prompts):
        key = tuple(prompts)
        if key not in self._text:
            if len(self._text) > 16:
                self._text.clear()
            self._text[key] = self.prior.text(list(prompts), self.negative)
        return self._text[key]

    def draw(self, B: int, shape):
        """(t, ε) for a batch, from the fixed-seed generator (call order makes runs reproducible)."""
        import torch
        t = torch.randint(self.t_min, self.t_max + 1, (B,), generator=self.gen)
        noise = torch.randn((B,) + tuple(shape), generator=self.gen)
        return t, noise

    def grad(self, x0, t, noise, prompts, control):
        """g = w(t)(ε̂ − ε) for given x₀, t, ε (no graph)."""
        import torch
        with torch.no_grad():
            a = self.prior.alphas_cumprod[t].view(-1, 1, 1, 1).to(x0.dtype)
            x_t = a.sqrt() * x0 + (1 - a).sqrt() * noise
            eu, ec = self.prior.eps(x_t, t, self._cond(prompts), control, x0=x0)
            e_hat = eu + self.scale * (ec - eu)
            # not cleaned of NaN/inf: a prior that predicts them must stop the run (the trainer's NaN stop names the
            # term), not silently guide with zeros
            return self.weight(t).view(-1, 1, 1, 1).to(x0.dtype) * (e_hat - noise)

    def loss(self, images, prompts: list, control=None):
        """images (B,3,H,W) in [0,1] (any size: resized to the prior's input, bilinear with antialiasing)."""
        import torch
        import torch.nn.functional as F
        R = self.prior.resolution
        if images.shape[-1] != R or images.shape[-2] != R:
            images = F.interpolate(images, size=(R, R), mode="bilinear", align_corners=False,
                                   antialias=images.shape[-1] > R)
        x0 = self.prior.encode(images)
        t, noise = self.draw(x0.shape[0], x0.shape[1:])
        g = self.grad(x0.detach(), t, noise, prompts, control)
        loss = (g * x0).sum()
        step = SDSStep(t=t.numpy(), w=self.weight(t).numpy(), grad_norm=float(torch.linalg.vector_norm(g)))
        if step.grad_norm == 0.0:
            raise ValueError(f"guidance: the {self.prior.describe()} gave an SDS gradient of exactly zero (ε̂ = ε at "
                             f"t = {t.tolist()}): its weights cannot guide; check them or set guidance.prior=none")
        return loss, step
