"""2DGS densification as a strategy object (the training loop only calls its hooks; cf. gsplat strategy/default.py).

After each backward pass ``step_post_backward`` accumulates, per surfel, the screen-space positional gradient of
the view (converted from pixels to NDC units, ×W/2, so the 3DGS/2DGS threshold 2e-4 applies) and a visibility
count. Every ``interval`` iterations in [start, stop): surfels whose mean gradient exceeds ``grad_threshold``
are cloned when small (max scale ≤ percent_dense·extent) or split in their tangent plane into two samples of
their Gaussian with scales / 1.6 when large; surfels with opacity < ``min_opacity`` or a scale above
0.1·extent are pruned. Every ``opacity_reset_interval`` iterations opacities are clamped to 0.01 (3DGS). The
optimizer moments follow the rows (new rows start at zero).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import DensifyConfig
from ..geometry import quat_matrix
from ..surfels import opacity_logit


@dataclass
class DensifyStrategy:
    cfg: DensifyConfig
    extent: float
    stats: object = None   # lgs_mi.render.SurfelStatistics of the current surfels

    def reset_stats(self, n: int) -> None:
        from ..render import SurfelStatistics
        self.stats = SurfelStatistics(n)

    def step_post_backward(self, out, width: int, rows: int | None = None) -> None:
        """Accumulate the view's statistics of the first ``rows`` surfels of the render (the trainable ones: stages
        render them first, frozen layers after)."""
        n = out.num_surfels if rows is None else rows
        if self.stats is None or len(self.stats.views_seen) != n:
            self.reset_stats(n)
        self.stats.add(out, scale=width / 2.0, rows=n)

    def densifies_at(self, it: int) -> bool:
        """Whether ``maybe_densify(it, ...)`` (called after step ``it - 1``) clones, splits and prunes."""
        c = self.cfg
        return c.start <= it < c.stop and it > 0 and it % c.interval == 0

    def maybe_densify(self, it: int, params: dict, layers: np.ndarray, optim, rng) -> tuple[dict, np.ndarray, dict]:
        """Returns (params, layers, info); params are numpy arrays when something changed, else unchanged."""
        c = self.cfg
        info = {}
        if self.densifies_at(it):
            params, layers, info = self._densify(params, layers, optim, rng)
        if c.opacity_reset_interval and it > 0 and it % c.opacity_reset_interval == 0 and it < c.stop:
            import mitsuba as mi
            o = np.asarray(params["opacity_logits"].numpy())
            params = dict(params)
            params["opacity_logits"] = mi.TensorXf(np.minimum(o, opacity_logit(0.01)).astype(np.float32))
            info["opacity_reset"] = True
        return params, layers, info

    def _densify(self, params, layers, optim, rng):
        import mitsuba as mi
        c = self.cfg
        P = {k: np.asarray(v.numpy(), np.float64) for k, v in params.items()}
        n = len(P["means"])
        grads = self.stats.mean_grad2d()
        scales = np.exp(P["log_scales"])
        big = scales.max(1) > c.percent_dense * self.extent
        hot = grads >= c.grad_threshold
        room = max(0, c.max_surfels - n)
        clone = np.nonzero(hot & ~big)[0][:room]
        split = np.nonzero(hot & big)[0][: max(0, room - len(clone))]
        opac = 1 / (1 + np.exp(-P["opacity_logits"]))
        prune = (opac < c.min_opacity) | (scales.max(1) > 0.1 * self.extent)
        prune[split] = True  # split surfels are replaced by their two samples
        keep = np.nonzero(~prune)[0]
        # split samples: two per surfel, in its tangent plane
        R = quat_matrix(P["quats"][split])
        tu, tv = R[:, :, 0], R[:, :, 1]
        new = {k: [] for k in P}
        for _ in range(2):
            xi = rng.normal(size=(len(split), 2)) * scales[split]
            new["means"].append(P["means"][split] + tu * xi[:, :1] + tv * xi[:, 1:])
            new["log_scales"].append(P["log_scales"][split] - np.log(1.6))
            for k in ("quats", "opacity_logits", "sh"):
                new[k].append(P[k][split])
        src_rows = np.concatenate([keep, clone])
        out = {}
        for k in P:
            parts = [P[k][keep], P[k][clone]] + new[k]
            out[k] = mi.TensorXf(np.concatenate(parts).astype(np.float32))
        new_layers = np.concatenate([layers[keep], layers[clone], layers[split], layers[split]])
        optim.select_rows(src_rows, new_rows=2 * len(split))
        self.reset_stats(len(new_layers))
        return out, new_layers, {"cloned": int(len(clone)), "split": int(len(split)),
                                 "pruned": int((prune.sum() - len(split))), "surfels": int(len(new_layers))}
