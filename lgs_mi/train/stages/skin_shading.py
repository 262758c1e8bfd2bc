"""The subject's skin colour as a function of the surface normal in the capture pose (stage 2's
``skin_shading='normal'``).

Under lights fixed in the world (a photo, or a lit dataset) the skin's colour depends on which way the surface
faces: the torso under a t-shirt is shaded like the seen arms, neck and legs that face the same way. Fitted on the
seen skin surfels — their colours (SH DC) against their posed normals — a quadratic in the normal's components (the
span of real spherical harmonics up to degree 2, which approximates a Lambertian surface's irradiance under distant
light closely: Ramamoorthi & Hanrahan 2001), by least squares with a small ridge on the non-constant terms and
residual trimming (the residual: the L1 sum over the channels, against 2.5 × 1.4826 × its median, a rough robust
sigma), so that mislabelled source surfels (garment colours at the skin's edges) do not tilt it. The prediction is
clipped to the 2nd–98th percentile per channel of the last fit's inliers: a normal the seen skin never faced does
not extrapolate past the seen skin's colours. Self-shadowing (under the arms) is not modelled.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_SKIN = 50        # fewer seen skin surfels than this: no fit (the flat tone)
RIDGE = 1e-3         # ridge on the non-constant terms, per surfel
TRIM = 2.5           # residuals beyond this many robust sigmas are down-weighted ...
ROUNDS = 6           # ... over this many refits


def basis(n: np.ndarray) -> np.ndarray:
    """(N, 9): 1, x, y, z, xy, yz, xz, x² − y², 3z² − 1 of unit normals (N, 3)."""
    x, y, z = np.asarray(n, np.float64).T
    return np.stack([np.ones_like(x), x, y, z, x * y, y * z, x * z, x * x - y * y, 3 * z * z - 1], 1)


@dataclass
class SkinShading:
    coef: np.ndarray    # (9, C)
    lo: np.ndarray      # (C,) clip range of the prediction
    hi: np.ndarray

    @classmethod
    def fit(cls, normals: np.ndarray, colours: np.ndarray) -> "SkinShading | None":
        """From seen skin surfels' posed unit normals (N, 3) and colours (N, C); None below ``MIN_SKIN``."""
        colours = np.asarray(colours, np.float64)
        if len(colours) < MIN_SKIN:
            return None
        X = basis(normals)
        reg = RIDGE * len(X) * np.diag([0.0] + [1.0] * (X.shape[1] - 1))
        w = np.ones(len(X))
        for _ in range(ROUNDS):
            Xw = X * w[:, None]
            coef = np.linalg.solve(X.T @ Xw + reg, Xw.T @ colours)
            r = np.abs(colours - X @ coef).sum(1)
            w = np.where(r <= TRIM * 1.4826 * max(np.median(r), 1e-12), 1.0, 1e-3)
        kept = colours[w == 1.0] if (w == 1.0).sum() >= MIN_SKIN else colours   # the last fit's inliers
        lo, hi = np.percentile(kept, [2, 98], axis=0)
        return cls(coef, lo, hi)

    def __call__(self, normals: np.ndarray) -> np.ndarray:
        """Colours (N, C) at posed unit normals (N, 3)."""
        return np.clip(basis(normals) @ self.coef, self.lo, self.hi)
