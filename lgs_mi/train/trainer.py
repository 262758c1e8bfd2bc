"""The stage trainer: one loop for every stage; stages differ by their ``Stage`` object (parameters, frozen
layers, loss terms), never by a copy of the loop.

Per iteration: pick a training view (a seeded permutation per epoch) and a background, pose the canonical surfels
into the observed pose (``Poser``), render, sum the stage's loss terms, stop on NaN (keeping the last good
checkpoint), backward, let the densification strategy read the gradients, Adam step, densify. Checkpoints every
``checkpoint_every`` iterations (and after every held-out evaluation) hold the parameters, optimizer moments,
strategy statistics, RNG state, loss history, the evaluations so far and the seconds spent, so ``--resume``
continues where the run stopped. Bit-exact at any Dr.Jit thread count: the gradient sums that many lanes add into
one place (surfel parameters, depth pixels, camera corrections) are fixed-point sums (``render.gather``).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .. import backend
from ..timing import TIMER
from .data import check_stride, stride_of
from .optim import Adam, exp_schedule

GROUP_LR = {"means": "position", "sh": "sh", "opacity_logits": "opacity", "log_scales": "scaling", "quats": "rotation"}


class NaNError(RuntimeError):
    pass


class Trainer:
    def __init__(self, stage, cfg, run_dir: Path, progress: bool = True):
        backend.init()
        # a stride that leaves too little is refused before the run folder is made
        check_stride(stage.train, cfg.stride_width, setting=f"stride_width={cfg.stride_width}")
        self.stage, self.cfg, self.run = stage, cfg, Path(run_dir)
        self.progress = progress
        self.run.mkdir(parents=True, exist_ok=True)
        self.rng = np.random.default_rng(cfg.seed)
        self.it = 0
        self.history: list = []
        self.evals: list = []          # held-out evaluations so far (run_stage appends)
        self.saved_it: int | None = None
        self.saved_seconds = 0.0       # training + evaluation seconds up to the last checkpoint, over all parts
        self._seconds_before, self._t0 = 0.0, time.perf_counter()
        lr = cfg.lr
        sc = stage.spatial_lr_scale
        self.pos_lr = exp_schedule(lr.position_init * sc, lr.position_final * sc, cfg.iterations)
        self.optim = Adam({k: getattr(lr, v) if v != "position" else self.pos_lr(0) for k, v in GROUP_LR.items()})
        self.params, self.layers = stage.init_params(self.rng)
        self._order: list = []
        # a run starts on fresh proxies, as a new process does: margin proxies left by an earlier run in this
        # process (or its evaluation) would be reused and change which hits fill K
        from ..render.proxies import CACHE
        CACHE.clear()

    # ---- checkpoints ----------------------------------------------------------------------------------
    def _ckpt_path(self):
        return self.run / "checkpoint.npz"

    def elapsed(self) -> float:
        """Seconds of training, over every part of a resumed run."""
        return self._seconds_before + time.perf_counter() - self._t0

    def save(self) -> None:
        from .checkpoint import write_checkpoint
        st = self.stage.strategy.stats
        blob = {"it": self.it, "rng": self.rng.bit_generator.state, "history": self.history,
                "order": [int(i) for i in self._order], "optim": self.optim.state_dict(),
                "strategy": None if st is None else st.state_dict(), "evals": self.evals,
                "seconds": self.elapsed(), "dataset": self.stage.dataset_id, "extra": self.stage.extra_state()}
        write_checkpoint(self._ckpt_path(), self.params, self.layers, blob)
        self.saved_it, self.saved_seconds = self.it, blob["seconds"]
        # proxies are rebuilt after every checkpoint, as they are in a run resumed from it: margin reuse would
        # otherwise make the two differ where rays saturate K (which hits are kept depends on the proxies)
        from ..render.proxies import CACHE
        CACHE.clear()

    def load(self) -> None:
        import mitsuba as mi

        from .checkpoint import read_checkpoint
        p = self._ckpt_path()
        if not p.is_file():
            raise ValueError(f"{self.run}: no checkpoint to resume from")
        params, layers, blob = read_checkpoint(p)
        if blob["dataset"] != self.stage.dataset_id:
            raise ValueError(f"{self.run}: the run was made from another dataset ({blob['dataset']}); "
                             f"use a new run folder")
        self.params = {k: mi.TensorXf(v) for k, v in params.items()}
        self.layers = layers
        self.it, self.history, self._order = blob["it"], blob["history"], blob["order"]
        self.evals, self.saved_it, self.saved_seconds = blob["evals"], blob["it"], float(blob["seconds"])
        self._seconds_before, self._t0 = self.saved_seconds, time.perf_counter()
        self.rng.bit_generator.state = blob["rng"]
        self.optim.load_state_dict(blob["optim"])
        from ..render import SurfelStatistics
        self.stage.strategy.stats = None if blob["strategy"] is None else SurfelStatistics.from_state(blob["strategy"])
        self.stage.load_extra_state(blob.get("extra", {}))

    # ---- loop ------------------------------------------------------------------------------------------
    def _next_view(self):
        if not self._order:
            self._order = list(self.rng.permutation(len(self.stage.train)))
        return self.stage.train[self._order.pop()]

    def _strided(self, view):
        """The step's view: every s-th pixel of it from a random offset while ``stride_width`` asks for it
        (config), else the view itself (and no random draw)."""
        c = self.cfg
        s = stride_of(view.camera.width, c.stride_width)
        if s <= 1 or self.it >= c.stride_until * c.iterations:
            return view
        x0, y0 = (int(v) for v in self.rng.integers(s, size=2))
        return view.strided(s, x0, y0)

    def train(self, until: int | None = None) -> dict:
        import drjit as dr
        cfg = self.cfg
        end = min(cfg.iterations, until) if until is not None else cfg.iterations
        t0 = time.perf_counter()
        for k in self.params.values():
            dr.enable_grad(k)
        bar = None
        if self.progress and self.it < end:
            from ..report import progress_bar
            bar = progress_bar(end, self.it)
        while self.it < end:
            view = self._strided(self._next_view())
            bg = self._background()
            with TIMER.phase("render + losses"):
                out, terms = self.stage.step(self.it, self.params, self.layers, view, bg)
                loss = sum(terms.values())
            with TIMER.phase("loss values"):
                values = {k: float(v[0]) for k, v in terms.items()}
            # surrogate terms (SDS: Σ g·x₀) carry a gradient, not a meaningful value: left out of the logged loss
            lv = sum(v for k, v in values.items() if k not in self.stage.surrogate_terms)
            if not all(np.isfinite(v) for v in values.values()):
                bad = [k for k, v in values.items() if not np.isfinite(v)]
                why = (" — the diffusion prior's noise prediction was not finite: check its weights"
                       if "sds" in bad else "")
                raise NaNError(f"non-finite loss at iteration {self.it} (terms {bad or list(terms)}{why}); "
                               + self._last_good())
            with TIMER.phase("backward"):
                dr.backward(loss)
                self.stage.after_backward(self.it)
                self.stage.strategy.step_post_backward(out, view.camera.width, rows=len(self.layers))
            with TIMER.phase("optimizer"):
                self.optim.lrs["means"] = self.pos_lr(self.it)
                self.params = self.optim.step(self.params)
                self.params, self.layers, post = self.stage.after_step(self.it, self.params, self.layers,
                                                                       self.optim)
                for k, v in self.params.items():
                    if not bool(dr.all(dr.isfinite(v.array))):
                        raise NaNError(f"non-finite parameter {k} after iteration {self.it}; " + self._last_good())
            self.history.append({"it": self.it, "loss": lv, **values,
                                 "surfels": int(len(self.layers)), **out.stats_small, **post})
            self.it += 1
            with TIMER.phase("densify"):
                new, layers, info = self.stage.strategy.maybe_densify(self.it, self.params, self.layers,
                                                                       self.optim, self.rng)
            if info:
                self.params, self.layers = new, layers
                for v in self.params.values():
                    dr.enable_grad(v)
                self.history[-1].update(info)
            if self.it % cfg.checkpoint_every == 0 or self.it == end:
                with TIMER.phase("checkpoint"):
                    self.save()
            if bar is not None:
                bar.set_postfix(loss=f"{lv:.4f}", surfels=len(self.layers), refresh=False)
                bar.update(1)
        if bar is not None:
            bar.close()
        return {"iterations": self.it, "seconds": time.perf_counter() - t0}

    def _last_good(self) -> str:
        if self.saved_it is None:
            return (f"no checkpoint was written yet (the first comes at iteration {self.cfg.checkpoint_every}); "
                    f"nothing to resume from")
        return f"the last good checkpoint is {self._ckpt_path()} (iteration {self.saved_it}; --resume continues there)"

    def _background(self):
        b = self.cfg.background
        if b == "white":
            return (1.0, 1.0, 1.0)
        if b == "black":
            return (0.0, 0.0, 0.0)
        return tuple(float(v) for v in self.rng.random(3))

    def write_history(self) -> None:
        (self.run / "history.json").write_text(json.dumps(self.history))
