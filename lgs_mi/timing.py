"""Where a stage's time goes: a phase timer the trainer, the evaluation and the SDS hook report into.

Off by default (``TIMER.enabled = False``): ``phase()`` then costs one attribute test. Switched on (the stage
benchmark, ``benchmarks/stage.py``), every phase ends with ``dr.sync_thread()`` so Dr.Jit's queued kernels are
charged to the phase that launched them, and nested phases count their own time only (a parent's share excludes
its children): the shares of one run add up to the instrumented wall time. A phase is named by its path
(``render + losses/trace``: the ray cast of the training render; ``evaluation/trace``: that of the held-out
views). Dr.Jit evaluates lazily, so a phase is charged for the kernels it forces, not for the graph it only
records (the compositor's forward runs where the renderer reads its statistics).
"""
from __future__ import annotations

import time
from contextlib import contextmanager


class PhaseTimer:
    def __init__(self):
        self.enabled = False
        self.seconds: dict = {}
        self.calls: dict = {}
        self._stack: list = []

    def reset(self) -> None:
        self.seconds, self.calls, self._stack = {}, {}, []

    @contextmanager
    def phase(self, name: str):
        if not self.enabled:
            yield
            return
        import drjit as dr
        dr.sync_thread()
        t0 = time.perf_counter()
        self._stack.append([name, 0.0])          # [name, children's seconds]
        key = "/".join(n for n, _ in self._stack)
        try:
            yield
        finally:
            dr.sync_thread()
            total = time.perf_counter() - t0
            children = self._stack.pop()[1]
            self.seconds[key] = self.seconds.get(key, 0.0) + total - children
            self.calls[key] = self.calls.get(key, 0) + 1
            if self._stack:
                self._stack[-1][1] += total

    def summary(self) -> dict:
        """{phase: {"seconds", "calls", "share"}}, largest first."""
        tot = sum(self.seconds.values()) or 1.0
        return {k: {"seconds": v, "calls": self.calls[k], "share": v / tot}
                for k, v in sorted(self.seconds.items(), key=lambda kv: -kv[1])}


TIMER = PhaseTimer()
