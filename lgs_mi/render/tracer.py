"""Pass 1 (no AD): the K-buffer of surfel ids per ray, in depth order.

Successive ``ray_intersect_preliminary`` calls (up to K recorded hits), each from just past the previous hit, as
a wavefront:
one kernel and one ``dr.eval`` per layer, so that the recorded ids are materialised and the backward pass never
re-traces (``reference/mitsuba_drjit_findings.md`` §2.4). The primal transmittance is tracked with the same
α as the compositor so a ray stops as soon as T·(1−α) < T_min. Only the rays that hit something enter the
flat buffer, and its block size is the deepest layer any ray used, not K.
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from .surfel_math import SurfelFrame, eval_hits

INVALID = 0xFFFFFFFF


@dataclass
class KBuffer:
    ids: mi.UInt32          # [R_hit · block] surfel ids, INVALID where empty
    rays: mi.UInt32         # [R_hit] indices of the rays that hit at least one proxy
    block: int              # slots per ray in ``ids``
    hits: mi.UInt32         # [R] recorded hits per ray
    saturated: mi.Bool      # [R] filled K while still transmissive
    iterations: int          # wavefront steps taken (recorded hits + skipped re-hits)


def record(scene: mi.Scene, S: SurfelFrame, o: mi.Point3f, d: mi.Vector3f, pix: mi.Point2f, fwd: tuple,
           opts) -> KBuffer:
    R = dr.width(d)
    with dr.suspend_grad():
        Sd = S.detached()
        t_acc = opts.near / dr.maximum(d.x * fwd[0] + d.y * fwd[1] + d.z * fwd[2], 1e-6)
        T = dr.full(mi.Float, 1.0, R)
        active = dr.full(mi.Bool, True, R)
        count = dr.zeros(mi.UInt32, R)
        last = dr.full(mi.UInt32, INVALID, R)
        layers = []
        # A ray is moved only ε past each hit, so hits closer than ε along the ray are not lost; float32 error
        # can then return the surfel just recorded once more: such a re-hit is skipped (not recorded) and the
        # ray advances again. Iterations are capped at 2K + 4 so skipped re-hits cannot loop forever.
        for it in range(2 * int(opts.K) + 4):
            ray = mi.Ray3f(o + t_acc * d, d)
            pi = scene.ray_intersect_preliminary(ray, active=active)
            hit = active & pi.is_valid()
            sid = pi.prim_index >> 1
            new = hit & (sid != last)
            ids = dr.select(new, sid, INVALID)
            he, _ = eval_hits(Sd, ids, new, o, d, pix, fwd, opts)
            T = dr.select(new, T * (1.0 - he.alpha), T)
            slot = count
            count = count + dr.select(new, 1, 0)
            last = dr.select(new, sid, last)
            t_acc = dr.select(hit, t_acc + pi.t + opts.advance_eps, t_acc)
            active = hit & (T >= opts.T_min) & (count < int(opts.K))
            dr.eval(ids, slot, T, count, last, t_acc, active)
            layers.append((ids, slot))
            if not dr.any(active):
                break
        # still transmissive when the K-buffer filled: the rest of the ray is dropped, and counted
        saturated = (count >= int(opts.K)) & (T >= opts.T_min)
        used = int(dr.max(count)[0])
        rays = dr.compress(count > 0)
        rh = dr.width(rays)
        block = max(used, 1)
        flat = dr.full(mi.UInt32, INVALID, max(rh, 1) * block)
        if rh > 0:
            # the compacted position of every ray that hit (others are never written)
            inv = dr.zeros(mi.UInt32, R)
            dr.scatter(inv, dr.arange(mi.UInt32, rh), rays)
            for ids, slot in layers:
                dr.scatter(flat, ids, inv * block + slot, ids != INVALID)
        dr.eval(flat, saturated)
    return KBuffer(flat, rays, block, count, saturated, it + 1)
