"""SurfelCloud: the parameters of a set of 2D Gaussian surfels, their activations, layer labels and PLY I/O.

A surfel k has a centre p (metres), a rotation q (unit quaternion, w x y z), two scales (s_u, s_v) stored as
logs, an opacity stored as a logit, a colour as spherical-harmonics coefficients (degree 0..3, 3DGS
convention: colour = SH(dir)·c + 0.5, clamped at 0) and an integer layer label (0 body/inner, 1 garment/outer,
...). Tangents t_u, t_v are the first two columns of R(q), the normal is n = t_u × t_v.

Parameters are Dr.Jit tensors of the active variant (``mi.TensorXf``), so a trainer can enable gradients on
them directly. Layers are clouds that render together: ``SurfelCloud.concat([inner, outer])``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import backend

SH_C0 = 0.28209479177387814


def opacity_logit(opacity):
    """The stored parameter of an opacity in (0, 1): its logit (the renderer applies the sigmoid)."""
    opacity = np.asarray(opacity, np.float64)
    return np.log(opacity / (1.0 - opacity))


def sh_coeff_count(degree: int) -> int:
    return (degree + 1) ** 2


def _as_numpy(x, name: str, dtype=np.float64) -> np.ndarray:
    if x is None:
        raise ValueError(f"SurfelCloud.{name}: missing")
    if hasattr(x, "numpy") and not isinstance(x, np.ndarray):
        x = x.numpy()
    try:
        return np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise ValueError(f"SurfelCloud.{name}: cannot be read as a numeric array ({e})") from None


def validate_arrays(means, quats, log_scales, opacity_logits, sh, layers) -> None:
    """Raise ValueError naming the field for wrong shapes, non-finite values, zero quaternions, empty clouds."""
    n = means.shape[0] if means.ndim == 2 else -1
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"SurfelCloud.means: expected shape (N, 3), got {means.shape}")
    if n == 0:
        raise ValueError("SurfelCloud.means: the cloud is empty (N = 0)")
    expect = {"quats": (n, 4), "log_scales": (n, 2), "opacity_logits": (n,)}
    for name, arr in (("quats", quats), ("log_scales", log_scales), ("opacity_logits", opacity_logits)):
        if arr.shape != expect[name]:
            raise ValueError(f"SurfelCloud.{name}: expected shape {expect[name]}, got {arr.shape}")
    if sh.ndim != 3 or sh.shape[0] != n or sh.shape[2] != 3 or sh.shape[1] not in (1, 4, 9, 16):
        raise ValueError(f"SurfelCloud.sh: expected shape (N, (d+1)^2, 3) with d in 0..3 and N={n}, got {sh.shape}")
    if layers.shape != (n,):
        raise ValueError(f"SurfelCloud.layers: expected shape ({n},), got {layers.shape}")
    for name, arr in (("means", means), ("quats", quats), ("log_scales", log_scales),
                      ("opacity_logits", opacity_logits), ("sh", sh)):
        bad = ~np.isfinite(arr)
        if bad.any():
            idx = int(np.argwhere(bad.reshape(arr.shape[0], -1).any(axis=1))[0, 0])
            raise ValueError(f"SurfelCloud.{name}: {int(bad.sum())} non-finite value(s) (NaN/inf), first at surfel {idx}")
    qn = np.linalg.norm(quats, axis=1)
    if (qn < 1e-12).any():
        raise ValueError(f"SurfelCloud.quats: {int((qn < 1e-12).sum())} zero quaternion(s), first at surfel "
                         f"{int(np.argmax(qn < 1e-12))}")
    if (layers < 0).any():
        raise ValueError("SurfelCloud.layers: layer labels must be >= 0")


@dataclass(eq=False)
class SurfelCloud:
    """Surfel parameters as Dr.Jit tensors (N = number of surfels).

    means (N,3) world metres; quats (N,4) w x y z (normalised on use); log_scales (N,2) log of (s_u, s_v) in
    metres; opacity_logits (N,) logit of opacity; sh (N,(d+1)^2,3) SH coefficients; layers (N,) uint32 labels.
    """

    means: object
    quats: object
    log_scales: object
    opacity_logits: object
    sh: object
    layers: object

    # ---- construction ---------------------------------------------------------------------------------
    @classmethod
    def from_numpy(cls, means, quats, log_scales, opacity_logits, sh=None, layers=None, *, rgb=None,
                   layer: int | None = None) -> "SurfelCloud":
        """Build a cloud from array-likes, validating before anything reaches Dr.Jit.

        Colour is given either as SH coefficients ``sh`` (N,C,3) or as linear RGB ``rgb`` (N,3) in [0,1],
        converted to degree-0 SH. ``layer`` sets every label at once.
        """
        means = _as_numpy(means, "means")
        n = means.shape[0] if means.ndim == 2 else 0
        if sh is None and rgb is None:
            raise ValueError("SurfelCloud.sh: give either sh (N,C,3) or rgb (N,3)")
        if sh is None:
            rgb = _as_numpy(rgb, "rgb")
            if rgb.shape != (n, 3):
                raise ValueError(f"SurfelCloud.rgb: expected shape ({n}, 3), got {rgb.shape}")
            sh = ((rgb - 0.5) / SH_C0)[:, None, :]
        sh = _as_numpy(sh, "sh")
        if layers is None:
            layers = np.full(n, 0 if layer is None else layer)
        layers = _as_numpy(layers, "layers", np.int64)
        quats = _as_numpy(quats, "quats")
        log_scales = _as_numpy(log_scales, "log_scales")
        opacity_logits = _as_numpy(opacity_logits, "opacity_logits")
        validate_arrays(means, quats, log_scales, opacity_logits, sh, layers)
        backend.init()
        import mitsuba as mi
        f32 = lambda a: mi.TensorXf(np.ascontiguousarray(a, dtype=np.float32))
        return cls(f32(means), f32(quats), f32(log_scales), f32(opacity_logits), f32(sh),
                   mi.UInt32(np.ascontiguousarray(layers, dtype=np.uint32)))

    @classmethod
    def from_scales(cls, means, quats, scales, opacities, rgb, layer: int = 0) -> "SurfelCloud":
        """Build from activated values (positive scales, opacities in (0,1)); raises for non-positive scales."""
        scales = _as_numpy(scales, "scales")
        opacities = _as_numpy(opacities, "opacities")
        if not np.all(np.isfinite(scales)) or (scales <= 0).any():
            raise ValueError("SurfelCloud.scales: scales must be finite and > 0")
        if not np.all(np.isfinite(opacities)) or (opacities <= 0).any() or (opacities >= 1).any():
            raise ValueError("SurfelCloud.opacities: opacities must lie in the open interval (0, 1)")
        return cls.from_numpy(means, quats, np.log(scales), opacity_logit(opacities), rgb=rgb,
                              layer=layer)

    # ---- basic properties -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return int(round(np.sqrt(self.sh.shape[1]))) - 1

    def validate(self) -> None:
        """Check shapes and finiteness of the current values (evaluates the tensors)."""
        validate_arrays(*[_as_numpy(getattr(self, f), f) for f in
                          ("means", "quats", "log_scales", "opacity_logits", "sh")],
                        _as_numpy(self.layers, "layers", np.int64))

    def parameters(self) -> dict:
        """The differentiable parameter tensors by name (what an optimiser updates)."""
        return {"means": self.means, "quats": self.quats, "log_scales": self.log_scales,
                "opacity_logits": self.opacity_logits, "sh": self.sh}

    def to_numpy(self) -> dict:
        out = {k: np.array(v.numpy(), dtype=np.float64) for k, v in self.parameters().items()}
        out["layers"] = np.array(self.layers.numpy(), dtype=np.int64)
        return out

    # ---- activations (numpy views, for inspection and I/O) --------------------------------------------
    def scales_numpy(self) -> np.ndarray:
        return np.exp(np.asarray(self.log_scales.numpy(), dtype=np.float64))

    def rgb_numpy(self) -> np.ndarray:
        """(N,3) each surfel's view-independent colour, SH_C0·c₀ + 0.5 (not clipped)."""
        return SH_C0 * np.asarray(self.sh.numpy(), np.float64)[:, 0, :] + 0.5

    def opacities_numpy(self) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-np.asarray(self.opacity_logits.numpy(), dtype=np.float64)))

    # ---- layers ---------------------------------------------------------------------------------------
    @staticmethod
    def concat(clouds) -> "SurfelCloud":
        """Concatenate clouds (differentiable: gradients flow back to each part). SH degrees must match."""
        clouds = list(clouds)
        if not clouds:
            raise ValueError("SurfelCloud.concat: no clouds given")
        if len(clouds) == 1:
            return clouds[0]
        deg = {c.sh.shape[1] for c in clouds}
        if len(deg) != 1:
            raise ValueError(f"SurfelCloud.concat: clouds have different SH sizes {sorted(deg)}")
        import drjit as dr
        cat = lambda name: dr.concat([getattr(c, name) for c in clouds], axis=0)
        return SurfelCloud(cat("means"), cat("quats"), cat("log_scales"), cat("opacity_logits"), cat("sh"),
                           dr.concat([c.layers for c in clouds]))

    def subset(self, index) -> "SurfelCloud":
        """The surfels at ``index`` (bool mask or integer indices), differentiably gathered."""
        import drjit as dr
        import mitsuba as mi
        index = np.asarray(index)
        if index.dtype == bool:
            if index.shape != (len(self),):
                raise ValueError(f"SurfelCloud.subset: mask must have shape ({len(self)},), got {index.shape}")
            index = np.nonzero(index)[0]
        index = index.astype(np.int64).ravel()
        if index.size == 0:
            raise ValueError("SurfelCloud.subset: the selection is empty")
        if index.min() < 0 or index.max() >= len(self):
            raise ValueError(f"SurfelCloud.subset: indices out of range [0, {len(self)})")
        idx = mi.UInt32(index.astype(np.uint32))
        m = len(index)

        def take(t):
            width = int(np.prod(t.shape[1:])) if len(t.shape) > 1 else 1
            flat_idx = dr.repeat(idx, width) * width + dr.tile(dr.arange(mi.UInt32, width), m)
            return mi.TensorXf(dr.gather(mi.Float, t.array, flat_idx), shape=(m,) + tuple(t.shape[1:]))

        return SurfelCloud(take(self.means), take(self.quats), take(self.log_scales), take(self.opacity_logits),
                           take(self.sh), dr.gather(mi.UInt32, self.layers, idx))

    def with_layer(self, layer: int) -> "SurfelCloud":
        import drjit as dr
        import mitsuba as mi
        return SurfelCloud(self.means, self.quats, self.log_scales, self.opacity_logits, self.sh,
                           dr.full(mi.UInt32, int(layer), len(self)))

    def with_means(self, means) -> "SurfelCloud":
        """The cloud with its centres replaced by ``means`` ((N,3)); everything else shared."""
        import mitsuba as mi
        m = np.asarray(means, np.float32)
        if m.shape != (len(self), 3):
            raise ValueError(f"SurfelCloud.with_means: expected ({len(self)}, 3) centres, got {m.shape}")
        return SurfelCloud(mi.TensorXf(np.ascontiguousarray(m)), self.quats, self.log_scales, self.opacity_logits,
                           self.sh, self.layers)

    def with_radiance_scaled(self, ratio) -> "SurfelCloud":
        """Every surfel's colour, SH·c + 0.5 in every direction, times ``ratio`` ((N,) or per channel (N,3)): the DC
        coefficient becomes r·c₀ + (r − 1)·0.5 / C₀ and the higher bands r·c (a ratio of 1 keeps the bits;
        ``mesh.relight``)."""
        import mitsuba as mi
        r = np.asarray(ratio, np.float64)
        r = r.reshape(-1, 1) if r.ndim == 1 else r
        if r.shape not in ((len(self), 1), (len(self), 3)) or not (np.isfinite(r) & (r > 0)).all():
            raise ValueError(f"SurfelCloud.with_radiance_scaled: expected {len(self)} finite positive ratios (or "
                             f"{len(self)}×3), got shape {np.shape(ratio)}, min {r.min() if r.size else None}")
        sh = np.asarray(self.sh.numpy(), np.float64) * r[:, None, :]
        sh[:, 0, :] += (r - 1.0) * 0.5 / SH_C0
        return SurfelCloud(self.means, self.quats, self.log_scales, self.opacity_logits,
                           mi.TensorXf(np.ascontiguousarray(sh, dtype=np.float32)), self.layers)

    # ---- PLY I/O --------------------------------------------------------------------------------------
    def save_ply(self, path) -> None:
        from .ply import write_surfel_ply
        write_surfel_ply(path, self.to_numpy())

    @classmethod
    def load_ply(cls, path) -> "SurfelCloud":
        from .ply import read_surfel_ply
        d = read_surfel_ply(path)
        return cls.from_numpy(d["means"], d["quats"], d["log_scales"], d["opacity_logits"], sh=d["sh"],
                              layers=d["layers"])
