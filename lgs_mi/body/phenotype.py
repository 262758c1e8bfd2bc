"""Adult phenotypes for Anny: named presets and random sampling.

Anny's phenotype is six values in [0, 1] (``gender`` 0 = male, 1 = female; ``age``; ``muscle``; ``weight``;
``height``; ``proportions``). Its all-0.5 default is a ~13-year-old, so every preset sets an adult age
(0.8 ≈ 40 years by Anny's calibration). Heights measured on the Anny mesh (identity pose, z extent, age 0.8):
male 1.63 / 1.76 / 1.90 m and female 1.52 / 1.63 / 1.76 m at height 0.27 / 0.37 / 0.5.

Preset names are tokens joined by ``-``: one of ``male``/``female``, optionally one of
``slim``/``average``/``heavy`` and one of ``short``/``tall`` (e.g. ``female-heavy-short``).
"""
from __future__ import annotations

import numpy as np

PHENOTYPE_LABELS = ("gender", "age", "muscle", "weight", "height", "proportions")
_GENDER = {"male": 0.0, "female": 1.0}
_BUILD = {"slim": (0.2, 0.45), "average": (0.5, 0.5), "heavy": (0.9, 0.45)}   # weight, muscle
_HEIGHT = {"short": 0.27, "average": 0.37, "tall": 0.5}
ADULT_AGE = 0.8


def phenotype_preset(name: str) -> dict:
    """Phenotype dict of a named preset; raises ValueError listing the valid tokens."""
    tokens = [t for t in str(name).lower().split("-") if t]
    gender = [t for t in tokens if t in _GENDER]
    build = [t for t in tokens if t in _BUILD]
    height = [t for t in tokens if t in ("short", "tall")]
    unknown = [t for t in tokens if t not in _GENDER and t not in _BUILD and t not in ("short", "tall")]
    if unknown or len(gender) != 1 or len(build) > 1 or len(height) > 1:
        raise ValueError(f"phenotype preset {name!r}: expected 'male' or 'female', optionally one of "
                         f"{sorted(_BUILD)} and one of ['short', 'tall'], joined by '-'"
                         + (f" (unknown: {unknown})" if unknown else ""))
    w, m = _BUILD[build[0] if build else "average"]
    return {"gender": _GENDER[gender[0]], "age": ADULT_AGE, "muscle": m, "weight": w,
            "height": _HEIGHT[height[0] if height else "average"], "proportions": 0.5}


def check_phenotype(ph: dict) -> dict:
    """Validate a phenotype dict (keys from PHENOTYPE_LABELS, values in [0, 1]); fills missing keys with 0.5."""
    unknown = sorted(set(ph) - set(PHENOTYPE_LABELS))
    if unknown:
        raise ValueError(f"phenotype: unknown keys {unknown}; known: {list(PHENOTYPE_LABELS)}")
    out = {k: 0.5 for k in PHENOTYPE_LABELS}
    for k, v in ph.items():
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
            raise ValueError(f"phenotype.{k}: {v!r} is not a number in [0, 1]")
        v = float(v)
        if not np.isfinite(v) or v < 0 or v > 1:
            raise ValueError(f"phenotype.{k}: {v} is outside [0, 1]")
        out[k] = v
    return out


def random_adult(rng: np.random.Generator) -> dict:
    """A random realistic adult: gender uniform, age 0.77–0.9 (18–70 y), height around the preset heights,
    weight and muscle spread over the plausible range."""
    g = float(rng.integers(0, 2))
    return {"gender": g, "age": float(rng.uniform(0.77, 0.9)), "muscle": float(np.clip(rng.normal(0.5, 0.12), 0.2, 0.85)),
            "weight": float(np.clip(rng.normal(0.5, 0.18), 0.1, 0.95)),
            "height": float(np.clip(rng.normal(0.37, 0.06), 0.22, 0.55)), "proportions": float(rng.uniform(0.35, 0.65))}
