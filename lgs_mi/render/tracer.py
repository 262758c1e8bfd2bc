"""Pass 1 (no AD): the K-buffer of surfel ids per ray, in depth order.

One symbolic Dr.Jit loop (a single kernel; the ray cast is allowed there because nothing is differentiated)
casts ``ray_intersect_preliminary`` from just past each hit and scatters the ids of contributing hits into a
flat [R·K] buffer, which is then evaluated, so the backward pass never re-traces
(``docs/sources.md`` §2; a wavefront loop with one ``dr.eval`` per step measured 1.7×
slower on the human-scale scene). The primal transmittance uses the same α as the compositor, so a ray stops
as soon as T·(1−α) < T_min. Only the rays that hit something are kept, in blocks of the deepest slot any ray
used rather than K, rounded up to a multiple of 8: the block size is compiled into the compositor's kernels
(block sums and prefix sums), so an exact block made nearly every render of a fresh process compile new ones.
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from .surfel_math import SurfelFrame, eval_hits, slot_frame

INVALID = 0xFFFFFFFF
BLOCK_STEP = 8


@dataclass
class KBuffer:
    ids: mi.UInt32          # [R_hit · block] surfel ids, INVALID where empty
    rays: mi.UInt32         # [R_hit] indices of the rays that hit at least one proxy
    block: int              # slots per ray in ``ids``
    hits: mi.UInt32         # [R] recorded hits per ray
    saturated: mi.Bool      # [R] filled K while still transmissive
    out_of_steps: mi.Bool   # [R] still transmissive and looking when max_steps casts were spent
    casts: int              # ray casts in all (recorded, non-contributing and skipped re-hits, misses)


def record(proxy, S: SurfelFrame, o: mi.Point3f, d: mi.Vector3f, pix: mi.Point2f, fwd: tuple,
           opts, traced=None) -> KBuffer:
    """The K-buffer of every ray (of the rays where ``traced``, an mi.Bool of R, is set: the others cast none)
    through the proxies of ``proxy`` (a ``proxies.ProxyScene``)."""
    scene, shift = proxy.scene, proxy.shift
    R = dr.width(d)
    K = int(opts.K)
    steps = int(opts.max_steps or 4 * K)
    with dr.suspend_grad():
        Sd = S.detached()
        flat = dr.full(mi.UInt32, INVALID, R * K)
        base = dr.arange(mi.UInt32, R) * K
        t_near = opts.near / dr.maximum(d.x * fwd[0] + d.y * fwd[1] + d.z * fwd[2], 1e-6)

        def cond(t_acc, T, count, last, active, cut, it):
            return active

        def body(t_acc, T, count, last, active, cut, it):
            # find the next proxy along the ray
            pi = scene.ray_intersect_preliminary(mi.Ray3f(o + t_acc * d, d), active=active)
            hit = active & pi.is_valid()
            sid = pi.prim_index >> shift
            fresh = hit & (sid != last)          # not a float32 re-hit of the surfel just seen
            # evaluate it exactly; only contributing hits take a slot
            he = eval_hits(slot_frame(Sd, dr.select(fresh, sid, 0), fresh), fresh, o, d, pix, fwd, opts)
            new = fresh & he.contrib
            dr.scatter(flat, sid, base + count, new)
            T = dr.select(new, T * (1.0 - he.alpha), T)
            count = count + dr.select(new, 1, 0)
            last = dr.select(hit, sid, last)
            t_acc = dr.select(hit, t_acc + pi.t + opts.advance_eps, t_acc)
            it = it + 1
            go_on = hit & (T >= opts.T_min) & (count < K)
            cut = go_on & (it >= steps)
            return t_acc, T, count, last, go_on & (it < steps), cut, it

        state = (t_near, dr.full(mi.Float, 1.0, R), dr.zeros(mi.UInt32, R), dr.full(mi.UInt32, INVALID, R),
                 dr.full(mi.Bool, True, R) if traced is None else mi.Bool(traced), dr.full(mi.Bool, False, R),
                 dr.zeros(mi.UInt32, R))
        _, T, count, _, _, cut, it = dr.while_loop(state, cond, body, label="lgs_mi_kbuffer")
        saturated = (count >= K) & (T >= opts.T_min)
        dr.eval(flat, count, saturated, cut, it)

        # keep only the rays that hit, in blocks of the deepest slot any ray used
        used = int(dr.max(count)[0])
        rays = dr.compress(count > 0)
        rh = dr.width(rays)
        block = min(K, -(-max(used, 1) // BLOCK_STEP) * BLOCK_STEP)
        if rh > 0:
            j = dr.arange(mi.UInt32, rh * block)
            src = dr.gather(mi.UInt32, rays, j // block) * K + j % block
            ids = dr.gather(mi.UInt32, flat, src)
        else:
            ids = dr.full(mi.UInt32, INVALID, block)
        dr.eval(ids)
        casts = int(dr.sum(it)[0])
    return KBuffer(ids, rays, block, count, saturated, cut, casts)


def resort(kb: KBuffer, S: SurfelFrame, o: mi.Point3f, d: mi.Vector3f, pix: mi.Point2f, fwd: tuple,
           opts) -> tuple[KBuffer, int]:
    """Put each ray's recorded hits in exact depth order (needed after tracing stale margin proxies, see
    ``proxies``); returns the K-buffer and the number of rays that were out of order. Rows already in order
    are left as they are; the others are sorted on the host (stable, empty slots last)."""
    import numpy as np
    if dr.width(kb.rays) == 0 or kb.block < 2:
        return kb, 0
    with dr.suspend_grad():
        Sd = S.detached()
        B = kb.block
        slot = dr.arange(mi.UInt32, dr.width(kb.ids))
        ray = dr.gather(mi.UInt32, kb.rays, slot // B)
        valid = kb.ids != INVALID
        ids = dr.select(valid, kb.ids, 0)
        he = eval_hits(slot_frame(Sd, ids, valid), valid, dr.gather(mi.Point3f, o, ray), dr.gather(mi.Vector3f, d, ray),
                       dr.gather(mi.Point2f, pix, ray), fwd, opts)
        z = dr.select(valid, he.z, 1e30)
        dr.eval(z)
    zn = np.asarray(z.numpy()).reshape(-1, B)
    bad = np.nonzero((np.diff(zn, axis=1) < 0).any(1))[0]
    if len(bad) == 0:
        return kb, 0
    idn = np.asarray(kb.ids.numpy()).reshape(-1, B).copy()
    order = np.argsort(zn[bad], axis=1, kind="stable")
    idn[bad] = np.take_along_axis(idn[bad], order, 1)
    return KBuffer(mi.UInt32(idn.ravel()), kb.rays, kb.block, kb.hits, kb.saturated, kb.out_of_steps,
                   kb.casts), int(len(bad))
