"""The compositor's gather of surfel quantities into slots, with an adjoint that does not depend on threads.

The backward pass of a plain ``dr.gather`` is a float ``scatter_add``: every (ray, hit) slot adds its gradient to
its surfel's, and with several Dr.Jit threads the order of those additions follows the thread schedule, so two
runs of one seed differ in the last bits from the first step (1e-7, grown to 1e-3 over a training run).

``exact_slot_frame`` gathers the same values, and its adjoint sums in fixed point instead: per gradient component,
every slot's value is scaled by one power of two 2^e (e chosen from the largest |value| and the number of slots,
so that no partial sum can pass 2^62), rounded to a 64-bit integer and added with integer atomics, which are exact
and so independent of the order; the sum is scaled back by 2^-e. The result differs from the exact sum by at most
(slots × max|value|) · 2^-62 per surfel, well below float32's own rounding of the value, and it is the same on
every run, at any thread count, on either backend. A surfel that gets a NaN/inf gradient gets NaN, so the
trainer's NaN stop still sees it.

Cost: one maximum per component (read back together), and 64-bit atomics in place of 32-bit ones
(``docs/training.md`` gives the measured ratio; ``RenderOptions.deterministic=False`` keeps the float atomics).
"""
from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi

from .surfel_math import SurfelFrame

# the differentiable per-surfel fields (extent is detached, layer an integer label)
DIFF_FIELDS = ("p", "tu", "tv", "n", "s", "opacity", "color", "c2d", "cz")
HEADROOM_BITS = 62


def _components(x) -> list:
    return [x] if isinstance(x, mi.Float) else [x[i] for i in range(len(x))]


def _rebuild(like, comps: list):
    return comps[0] if isinstance(like, mi.Float) else type(like)(*comps)


def fixed_point_sum(values: list, ids: mi.UInt32, valid: mi.Bool, n: int) -> list:
    """Per component array in ``values`` (slot-length Floats), the per-surfel sums Σ_{slots of i} v, order-free."""
    dr.eval(*values)   # one kernel for every component (else each reduction below recomputes the backward)
    k = len(values)
    slots = max(dr.width(ids), 1)        # bounds the number of addends of any one sum
    finite = [valid & dr.isfinite(v) for v in values]
    # every component's peak |v| and whether it holds a NaN/inf, in one kernel and one read-back (max and a
    # plain scatter of the same value are order-free)
    peak_arr, bad_arr = dr.zeros(mi.Float, k), dr.zeros(mi.UInt32, k)
    for c, (v, f) in enumerate(zip(values, finite)):
        dr.scatter_reduce(dr.ReduceOp.Max, peak_arr, dr.abs(v), mi.UInt32(c), f)
        dr.scatter(bad_arr, mi.UInt32(1), mi.UInt32(c), valid & ~f)
    dr.eval(peak_arr, bad_arr)
    peaks, broken = peak_arr.numpy().tolist(), bad_arr.numpy().tolist()
    out = []
    for v, f, m, bad in zip(values, finite, peaks, broken):
        if m == 0.0:
            acc = dr.zeros(mi.Float, n)
        else:
            e = HEADROOM_BITS - math.ceil(math.log2(m * slots))
            # the scales are opaque: as literals, each new e would compile a new kernel
            q = mi.Int64(mi.Float64(v) * dr.opaque(mi.Float64, math.ldexp(1.0, e)))
            iacc = dr.zeros(mi.Int64, n)
            dr.scatter_reduce(dr.ReduceOp.Add, iacc, q, ids, f)
            acc = mi.Float(mi.Float64(iacc) * dr.opaque(mi.Float64, math.ldexp(1.0, -e)))
        if bad:
            # NaN where a surfel got a NaN/inf gradient, so the trainer's NaN stop sees it (a float scatter-add
            # was seen to drop a NaN addend on the llvm backend)
            hit = dr.zeros(mi.Bool, n)
            dr.scatter(hit, True, ids, valid & ~f)
            acc = dr.select(hit, dr.nan, acc)
        out.append(acc)
    return out


class _ExactGather(dr.CustomOp):
    """Gathers of several sources at one index; the adjoint is :func:`fixed_point_sum` (one sync for all)."""

    def eval(self, sources, index, active, n):
        self.index, self.active, self.n = index, active, n
        return tuple(dr.gather(type(f), f, index, active) for f in sources)

    def forward(self):
        g = self.grad_in("sources")
        self.set_grad_out(tuple(dr.gather(type(f), f, self.index, self.active) for f in g))

    def backward(self):
        go = self.grad_out()
        comps = [c for g in go for c in _components(g)]
        sums = fixed_point_sum(comps, self.index, self.active, self.n)
        res, k = [], 0
        for g in go:
            m = len(_components(g))
            res.append(_rebuild(g, sums[k:k + m]))
            k += m
        self.set_grad_in("sources", tuple(res))

    def name(self):
        return "lgs_mi_exact_gather"


def exact_gather(sources: tuple, index: mi.UInt32, active=True) -> tuple:
    """``dr.gather(type(s), s, index, active)`` for each source (all of one width, element-typed: Float,
    Vector3f, ...), with the order-free adjoint."""
    active = active if isinstance(active, mi.Bool) else dr.full(mi.Bool, bool(active), dr.width(index))
    return dr.custom(_ExactGather, tuple(sources), index, active, dr.width(sources[0]))


def exact_slot_frame(S: SurfelFrame, ids: mi.UInt32, valid: mi.Bool) -> SurfelFrame:
    """``slot_frame`` whose adjoint sums each surfel's slot gradients in fixed point (order-free, see above)."""
    got = dict(zip(DIFF_FIELDS, exact_gather(tuple(getattr(S, f) for f in DIFF_FIELDS), ids, valid)))
    got["extent"] = dr.gather(type(S.extent), S.extent, ids, valid)
    got["layer"] = dr.gather(mi.UInt32, S.layer, ids, valid)
    return SurfelFrame(**got)
