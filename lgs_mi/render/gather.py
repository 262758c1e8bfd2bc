"""The compositor's gather of surfel quantities into slots, with an adjoint that does not depend on threads.

The backward pass of a plain ``dr.gather`` is a float ``scatter_add``: every (ray, hit) slot adds its gradient to
its surfel's, and with several Dr.Jit threads the order of those additions follows the thread schedule, so two
runs of one seed differ in the last bits from the first step (1e-7, grown to 1e-3 over a training run).

``exact_slot_frame`` gathers the same values, and its adjoint sums in fixed point instead (:func:`fixed_point_sum`):
per gradient component and surfel, every slot's value is scaled by a power of two chosen from that surfel's largest
|value| and its number of slots (so that no partial sum can pass 2^62), rounded to a 64-bit integer and added with
integer atomics, which are exact and so independent of the order; the sum is scaled back. The result is within
float32's own rounding of the exact sum, relative to each surfel's own gradients, and it is the same on every run,
at any thread count, on either backend. A surfel that gets a NaN/inf gradient in any component gets NaN in all of
them, so the trainer's NaN stop still sees it (it may then name another of the surfel's parameters than the one
that went wrong first).

Cost: a per-surfel maximum and count, and 64-bit atomics in place of 32-bit ones, all on the device
(``docs/training.md`` gives the measured ratio; ``RenderOptions.deterministic=False`` keeps the float atomics).
"""
from __future__ import annotations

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


def _pow2(e):
    """2^e as an exact Float64 from its exponent bits (``e`` an Int64 array, -1022 ≤ e ≤ 1023)."""
    return dr.reinterpret_array(mi.Float64, mi.UInt64(e + 1023) << 52)


def fixed_point_sum(values: list, ids: mi.UInt32, valid: mi.Bool, n: int) -> list:
    """Per component array in ``values`` (slot-length Floats), the per-surfel sums Σ_{slots of i} v, order-free.

    Each surfel i gets its own scale 2^e_i from its own peak |v| over all components and its own number of slots
    c_i: with peak_i · c_i < 2^E_i (E_i from the floats' exponent bits), e_i = 62 − E_i, so no partial sum can pass
    2^62. Each slot's value times its surfel's scale is rounded to the nearest 64-bit integer, the integers are added
    with atomics (exact, so in any order the same), and the sum is scaled back: the error of each of the surfel's
    sums is at most c_i / 2 · 2^-e_i < peak_i · c_i² · 2^-62 (≈ 2e-13 of its largest gradient for a thousand slots),
    whatever the other surfels' gradients are. Everything stays on the device (no read-back): the peaks (an integer
    max of exponents) and the counts (an integer sum) are order-free too.
    """
    dr.eval(*values)   # one kernel for every component (else each reduction below recomputes the backward)
    count = dr.zeros(mi.UInt32, n)
    dr.scatter_reduce(dr.ReduceOp.Add, count, mi.UInt32(1), ids, valid)
    finite = [valid & dr.isfinite(v) for v in values]
    # each surfel's peak exponent over all its components: the float32 exponent bits of |v| (an integer max, so
    # order-free; one scale per surfel is gathered once per slot for every component); peak < 2^(bits - 126).
    # The max over a slot's components is taken first, so one atomic max per slot, not one per component (an
    # atomic max is a compare-and-swap loop; the same peaks)
    top = None
    for v, f in zip(values, finite):
        b = dr.select(f, dr.reinterpret_array(mi.UInt32, dr.abs(v)) >> 23, 0)
        top = b if top is None else dr.maximum(top, b)
    pk = dr.zeros(mi.UInt32, n)
    dr.scatter_reduce(dr.ReduceOp.Max, pk, top, ids, valid & (top > 0))
    dr.eval(count, pk)
    cbits = dr.reinterpret_array(mi.UInt64, mi.Float64(count))
    E = mi.Int64(pk) - 126 + mi.Int64((cbits >> 52) & 0x7FF) - 1022     # peak · count < 2^E
    e = dr.select(pk > 0, dr.clip(HEADROOM_BITS - E, -1000, 1000), 0)
    scale_s = dr.gather(mi.Float64, _pow2(e), ids, valid)
    unscale = _pow2(-e)
    sums, all_finite = [], None
    for v, f in zip(values, finite):
        q = mi.Int64(dr.round(mi.Float64(v) * scale_s))
        iacc = dr.zeros(mi.Int64, n)
        dr.scatter_reduce(dr.ReduceOp.Add, iacc, q, ids, f)
        sums.append(mi.Float(mi.Float64(iacc) * unscale))
        all_finite = f if all_finite is None else all_finite & f
    # NaN in every component of a surfel that got a NaN/inf gradient in any, so the trainer's NaN stop sees it (a
    # float scatter-add was seen to drop a NaN addend on the llvm backend); one scatter for all components
    hit = dr.zeros(mi.Bool, n)
    dr.scatter(hit, True, ids, valid & ~all_finite)
    out = [dr.select(hit, dr.nan, acc) for acc in sums]
    dr.eval(*out)      # together: left lazy, each sum was traced into the later kernels separately (7× slower)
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
