"""Adam on Dr.Jit tensors with per-group learning rates, checkpointable state and row surgery.

The update is Kingma & Ba's with bias correction, β = (0.9, 0.999), ε = 1e-15 (the 3DGS value). Unlike
``mi.ad.Adam`` the moments are plain tensors this class owns, so densification can gather rows (clone, split,
prune keep their rows' moments; new rows start at zero, as in 3DGS) and a checkpoint can store them.
"""
from __future__ import annotations

import numpy as np


class Adam:
    def __init__(self, lrs: dict, betas=(0.9, 0.999), eps: float = 1e-15):
        self.lrs = dict(lrs)
        self.b1, self.b2 = betas
        self.eps = eps
        self.m: dict = {}
        self.v: dict = {}
        self.t = 0

    def step(self, params: dict) -> dict:
        """One update of every tensor in ``params`` that has a gradient; returns new grad-enabled tensors."""
        import drjit as dr
        import mitsuba as mi
        self.t += 1
        out = {}
        # opaque: the step's scalars change every iteration (bias correction, the decaying position rate); as
        # literals they made every update kernel a new one, compiled afresh in every iteration of a fresh process
        op = lambda x: dr.opaque(mi.Float, float(x))
        c1 = op(1 - self.b1 ** self.t)
        c2 = op(1 - self.b2 ** self.t)
        for k, p in params.items():
            lr = self.lrs.get(k, 0.0)
            g = dr.grad(p)
            if lr == 0.0:
                out[k] = mi.TensorXf(dr.detach(p))
                dr.enable_grad(out[k])
                continue
            if k not in self.m or tuple(self.m[k].shape) != tuple(p.shape):
                self.m[k] = dr.zeros(mi.TensorXf, p.shape)
                self.v[k] = dr.zeros(mi.TensorXf, p.shape)
            m = self.b1 * self.m[k] + (1 - self.b1) * g
            v = self.b2 * self.v[k] + (1 - self.b2) * dr.square(g)
            new = dr.detach(p) - op(lr) * (m / c1) / (dr.sqrt(v / c2) + self.eps)
            dr.eval(m, v, new)
            self.m[k], self.v[k] = m, v
            out[k] = mi.TensorXf(new)
            dr.enable_grad(out[k])
        return out

    def select_rows(self, index: np.ndarray, new_rows: int = 0) -> None:
        """Keep moments of rows ``index`` (in that order) and append ``new_rows`` zero rows."""
        import mitsuba as mi
        for d in (self.m, self.v):
            for k, t in list(d.items()):
                a = np.asarray(t.numpy())
                a = np.concatenate([a[index], np.zeros((new_rows,) + a.shape[1:], a.dtype)])
                d[k] = mi.TensorXf(a)

    def state_dict(self) -> dict:
        s = {"t": self.t, "lrs": dict(self.lrs)}
        for name, d in (("m", self.m), ("v", self.v)):
            for k, t in d.items():
                s[f"{name}.{k}"] = np.asarray(t.numpy())
        return s

    def load_state_dict(self, s: dict) -> None:
        import mitsuba as mi
        self.t = int(s["t"])
        self.lrs = dict(s["lrs"])
        self.m, self.v = {}, {}
        for key, val in s.items():
            if key.startswith(("m.", "v.")):
                (self.m if key[0] == "m" else self.v)[key[2:]] = mi.TensorXf(np.asarray(val, np.float32))


def adam_numpy(x, g, m, v, t: int, lr, eps: float = 1e-12, betas=(0.9, 0.999)):
    """One Adam step on small numpy parameters (camera corrections, colours of a few surfels): updates ``m`` and
    ``v`` in place, returns the new ``x``; ``t`` is the 1-based step count of these moments."""
    b1, b2 = betas
    m *= b1
    m += (1 - b1) * g
    v *= b2
    v += (1 - b2) * g * g
    return x - lr * (m / (1 - b1 ** t)) / (np.sqrt(v / (1 - b2 ** t)) + eps)


def exp_schedule(lr_init: float, lr_final: float, max_steps: int):
    """3DGS position schedule: log-linear from lr_init to lr_final over max_steps."""
    def f(step: int) -> float:
        t = min(max(step / max(max_steps, 1), 0.0), 1.0)
        return float(np.exp((1 - t) * np.log(lr_init) + t * np.log(lr_final)))
    return f
