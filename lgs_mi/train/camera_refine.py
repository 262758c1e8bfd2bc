"""Per-view camera refinement: small rigid corrections of estimated (COLMAP) cameras, learnt with the surfels.

A view's correction δ = (ω, τ) moves the posed scene for that view only: x' = R(ω)(x − c) + c + τ, with c the
subject's centre (rotating about the subject keeps ω and τ decoupled) and R(ω) the rotation of the unit
quaternion normalise(1, ω/2); surfel rotations turn by the same R. Moving the scene by (R, τ) is the same as moving
the camera by its inverse, so this refines the camera while the renderer keeps its fixed-camera contract.

Why: COLMAP's cameras on the synthetic captures are within 0.05° and 0.3 % of the truth, yet they shift the
subject by 0.37 px (median) and up to 1.2 px (the worst view's median) at 512² against the GT cameras — enough to
blur every silhouette the surfels are fitted to.

Each view is seen once per epoch, so a dense Adam (moments decaying between a view's visits) would barely move
it: the optimiser here is a sparse Adam (per-view step counters; a row updates only when its view was rendered),
with its rate decayed log-linearly to ``lr_final_scale``× over the run. Held-out views get the same correction by
*test-time alignment* before they are scored: the surfels frozen, δ of each test view fitted to its image with L1
(``align_steps`` Adam steps) — the usual protocol when test cameras are estimated too (BARF, NoPe-NeRF).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..schema import ranged


@dataclass
class CameraRefineConfig:
    enabled: str = ranged("auto", choices=("auto", "on", "off"))  # 'auto': on for capture datasets (estimated cameras), 'on', 'off'
    lr_rotation: float = 3e-4        # rad per step
    lr_translation: float = 5e-4     # m per step
    lr_final_scale: float = ranged(0.1, lo=0.0, hi=1.0, lo_open=True)
    start: int = 0
    align_steps: int = 40            # test-time alignment steps per held-out view
    align_lr_rotation: float = 2e-4
    align_lr_translation: float = 4e-4

    def active(self, kind: str) -> bool:
        return self.enabled == "on" or (self.enabled == "auto" and kind == "capture")


def rigid_cloud(cloud, delta, centre):
    """The cloud moved by δ = (ω, τ) (a length-6 Float, differentiable) about ``centre`` (3 floats)."""
    import drjit as dr
    import mitsuba as mi

    from ..body.canonical import frame_to_quat
    from ..render.surfel_math import quat_to_frame
    from ..surfels import SurfelCloud
    from ..render.gather import exact_gather
    # one lane per surfel, so the adjoint's sum over surfels is the order-free one (render.gather)
    g = lambda i: exact_gather((delta,), dr.full(mi.UInt32, i, len(cloud)))[0]
    w, tau = mi.Vector3f(g(0), g(1), g(2)), mi.Vector3f(g(3), g(4), g(5))
    q = mi.Vector4f(1.0, 0.5 * w.x, 0.5 * w.y, 0.5 * w.z)
    rx, ry, rz = quat_to_frame(q)               # columns of R
    R = lambda v: rx * v.x + ry * v.y + rz * v.z
    c = mi.Vector3f(*[float(v) for v in centre])
    x = dr.unravel(mi.Vector3f, cloud.means.array)
    y = R(x - c) + c + tau
    tu, tv, n = quat_to_frame(dr.unravel(mi.Vector4f, cloud.quats.array))
    q2 = frame_to_quat(R(tu), R(tv), R(n))
    k = len(cloud)
    return SurfelCloud(mi.TensorXf(dr.ravel(y), shape=(k, 3)), mi.TensorXf(dr.ravel(q2), shape=(k, 4)),
                       cloud.log_scales, cloud.opacity_logits, cloud.sh, cloud.layers)


def correction_summary(delta: np.ndarray) -> dict:
    """Median and max rotation (degrees) and translation (mm) of corrections δ (V, 6)."""
    rot = np.degrees(np.linalg.norm(delta[:, :3], axis=1))
    tr = np.linalg.norm(delta[:, 3:], axis=1) * 1000
    return {"rotation_deg_median": float(np.median(rot)), "rotation_deg_max": float(rot.max()),
            "translation_mm_median": float(np.median(tr)), "translation_mm_max": float(tr.max())}


class ViewCorrections:
    """δ per training view, a sparse Adam over them, checkpoint state."""

    def __init__(self, names: list, centre, cfg: CameraRefineConfig, iterations: int):
        self.names = list(names)
        self.index = {n: i for i, n in enumerate(self.names)}
        self.centre = np.asarray(centre, np.float64)
        self.cfg, self.iterations = cfg, iterations
        V = len(self.names)
        self.delta = np.zeros((V, 6))
        self.m = np.zeros((V, 6))
        self.v = np.zeros((V, 6))
        self.t = np.zeros(V, np.int64)
        self._live = None                 # (view index, grad-enabled Float) of the current step

    def lr(self, it: int) -> np.ndarray:
        f = self.cfg.lr_final_scale ** min(1.0, it / max(1, self.iterations))
        c = self.cfg
        return f * np.array([c.lr_rotation] * 3 + [c.lr_translation] * 3)

    def variable(self, name: str):
        """A grad-enabled δ for this step's view (its gradient is read by :meth:`step`)."""
        import drjit as dr
        import mitsuba as mi
        i = self.index[name]
        d = mi.Float(self.delta[i].astype(np.float32))
        dr.enable_grad(d)
        self._live = (i, d)
        return d

    def fixed(self, name: str):
        import mitsuba as mi
        return mi.Float(self.delta[self.index[name]].astype(np.float32))

    def step(self, it: int) -> None:
        import drjit as dr
        if self._live is None:
            return
        i, d = self._live
        self._live = None
        if it < self.cfg.start:
            return
        g = np.asarray(dr.grad(d).numpy(), np.float64)
        if not np.all(np.isfinite(g)):
            raise FloatingPointError(f"non-finite camera-correction gradient for view {self.names[i]}")
        from .optim import adam_numpy
        self.t[i] += 1
        self.delta[i] = adam_numpy(self.delta[i], g, self.m[i], self.v[i], int(self.t[i]), self.lr(it))

    def summary(self) -> dict:
        return correction_summary(self.delta)

    def state_dict(self) -> dict:
        return {"delta": self.delta, "m": self.m, "v": self.v, "t": self.t}

    def load_state_dict(self, s: dict) -> None:
        self.delta, self.m, self.v, self.t = (np.asarray(s[k]) for k in ("delta", "m", "v", "t"))
