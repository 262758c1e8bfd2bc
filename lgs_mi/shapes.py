"""Built-in procedural surfel subjects (until the Anny body model and scans arrive with the dataset issue).

``humanoid(n)`` samples surfels on the surface of a union of ellipsoids shaped like a standing adult (1.75 m,
metres, Z up, facing −Y, feet at z = 0): a body layer (label 0) over the whole figure, and a garment layer
(label 1, a striped shirt) 1 cm outside the torso and upper arms. Surfels lie in the tangent plane with
σ = 0.7·sqrt(area / n), the density used in the renderer findings' human-scale measurements.
"""
from __future__ import annotations

import numpy as np

from .geometry import quats_from_normals

# name: (centre, radii); body parts of a standing figure, arms lowered clear of the torso
BODY_PARTS = {
    "head": ((0.0, 0.0, 1.62), (0.09, 0.10, 0.12)),
    "neck": ((0.0, 0.0, 1.47), (0.05, 0.05, 0.07)),
    "torso": ((0.0, 0.0, 1.22), (0.17, 0.11, 0.26)),
    "pelvis": ((0.0, 0.0, 0.95), (0.16, 0.10, 0.12)),
    "upper_arm_l": ((0.25, 0.0, 1.19), (0.05, 0.05, 0.17)),
    "upper_arm_r": ((-0.25, 0.0, 1.19), (0.05, 0.05, 0.17)),
    "forearm_l": ((0.28, 0.0, 0.88), (0.04, 0.04, 0.15)),
    "forearm_r": ((-0.28, 0.0, 0.88), (0.04, 0.04, 0.15)),
    "hand_l": ((0.29, 0.0, 0.68), (0.03, 0.05, 0.07)),
    "hand_r": ((-0.29, 0.0, 0.68), (0.03, 0.05, 0.07)),
    "thigh_l": ((0.09, 0.0, 0.66), (0.08, 0.08, 0.23)),
    "thigh_r": ((-0.09, 0.0, 0.66), (0.08, 0.08, 0.23)),
    "shin_l": ((0.09, 0.0, 0.27), (0.055, 0.055, 0.2)),
    "shin_r": ((-0.09, 0.0, 0.27), (0.055, 0.055, 0.2)),
    "foot_l": ((0.09, -0.05, 0.04), (0.05, 0.11, 0.04)),
    "foot_r": ((-0.09, -0.05, 0.04), (0.05, 0.11, 0.04)),
}
GARMENT_PARTS = ("torso", "upper_arm_l", "upper_arm_r", "pelvis")
SKIN = np.array([0.80, 0.60, 0.48])
TROUSERS = np.array([0.15, 0.18, 0.30])
SHIRT_A, SHIRT_B = np.array([0.85, 0.15, 0.12]), np.array([0.95, 0.92, 0.85])


def _ellipsoid_samples(centre, radii, m, rng):
    """Area-uniform samples on an ellipsoid (rejection on the area element), with outward normals."""
    c, r = np.asarray(centre), np.asarray(radii)
    out_p, out_n = [], []
    gmax = r.max() * np.sort(r)[1]
    while sum(len(p) for p in out_p) < m:
        u = rng.normal(size=(4 * m, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        nrm = u / r
        g = np.linalg.norm(nrm * r.prod(), axis=1)  # area element relative to the sphere
        keep = rng.random(4 * m) < g / gmax
        out_p.append(c + u[keep] * r)
        out_n.append(nrm[keep] / np.linalg.norm(nrm[keep], axis=1, keepdims=True))
    return np.concatenate(out_p)[:m], np.concatenate(out_n)[:m]


def _ellipsoid_area(r):
    a, b, c = r
    p = 1.6075
    return 4 * np.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p)


def _inside(points, parts, offset=0.0, exclude=None):
    inside = np.zeros(len(points), dtype=bool)
    for name, (c, r) in parts.items():
        if name == exclude:
            continue
        q = (points - np.asarray(c)) / (np.asarray(r) + offset)
        inside |= (q * q).sum(1) < 1.0 - 1e-6
    return inside


def _shell(parts, n, offset, rng):
    areas = np.array([_ellipsoid_area(np.asarray(r) + offset) for _, r in parts.values()])
    counts = np.maximum(8, np.round(n * 1.6 * areas / areas.sum()).astype(int))
    pts, nrms, names = [], [], []
    for (name, (c, r)), m in zip(parts.items(), counts):
        p, nn = _ellipsoid_samples(c, np.asarray(r) + offset, m, rng)
        keep = ~_inside(p, parts, offset, exclude=name)
        pts.append(p[keep]); nrms.append(nn[keep]); names += [name] * int(keep.sum())
    p, nn, names = np.concatenate(pts), np.concatenate(nrms), np.array(names)
    sel = rng.permutation(len(p))[:n]
    return p[sel], nn[sel], names[sel]


def humanoid(n: int = 30000, *, garment: bool = True, garment_fraction: float = 0.3, seed: int = 0,
             opacity: float = 0.98):
    """Surfel clouds (body, garment) of the built-in humanoid; ``n`` surfels in all. Returns a list of clouds."""
    from .surfels import SurfelCloud
    if n < 100:
        raise ValueError(f"humanoid: need at least 100 surfels, got {n}")
    rng = np.random.default_rng(seed)
    n_g = int(round(n * garment_fraction)) if garment else 0
    clouds = []
    for layer, parts, count, off in ((0, BODY_PARTS, n - n_g, 0.0),
                                     (1, {k: BODY_PARTS[k] for k in GARMENT_PARTS}, n_g, 0.01)):
        if count == 0:
            continue
        p, nn, names = _shell(parts, count, off, rng)
        area = sum(_ellipsoid_area(np.asarray(r) + off) for _, r in parts.values())
        sigma = 0.7 * np.sqrt(area / count)
        if layer == 0:
            rgb = np.where(np.isin(names, ["thigh_l", "thigh_r", "shin_l", "shin_r", "pelvis"])[:, None],
                           TROUSERS, SKIN)
            rgb = np.where(np.isin(names, ["foot_l", "foot_r"])[:, None], np.array([0.1, 0.1, 0.1]), rgb)
        else:
            stripe = (np.floor(p[:, 2] / 0.04) % 2 == 0)[:, None]
            rgb = np.where(stripe, SHIRT_A, SHIRT_B)
        rgb = np.clip(rgb * rng.uniform(0.93, 1.07, (len(p), 1)), 0, 1)
        scales = sigma * rng.uniform(0.8, 1.25, (len(p), 2))
        clouds.append(SurfelCloud.from_scales(p, quats_from_normals(nn, rng), scales, np.full(len(p), opacity), rgb,
                                              layer=layer))
    return clouds
