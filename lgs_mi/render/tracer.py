"""Pass 1 (no AD): the K-buffer of surfel ids per ray, in depth order.

Up to K successive ``ray_intersect_preliminary`` calls, each from just past the previous hit, as a wavefront:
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
    layers_used: int


def record(scene: mi.Scene, S: SurfelFrame, o: mi.Point3f, d: mi.Vector3f, pix: mi.Point2f, fwd: tuple,
           opts) -> KBuffer:
    R = dr.width(d)
    with dr.suspend_grad():
        Sd = S.detached()
        t_acc = opts.near / dr.maximum(d.x * fwd[0] + d.y * fwd[1] + d.z * fwd[2], 1e-6)
        T = dr.full(mi.Float, 1.0, R)
        active = dr.full(mi.Bool, True, R)
        count = dr.zeros(mi.UInt32, R)
        layers = []
        for _ in range(int(opts.K)):
            ray = mi.Ray3f(o + t_acc * d, d)
            pi = scene.ray_intersect_preliminary(ray, active=active)
            hit = active & pi.is_valid()
            ids = dr.select(hit, pi.prim_index >> 1, INVALID)
            he, _ = eval_hits(Sd, ids, hit, o, d, pix, fwd, opts)
            T = dr.select(hit, T * (1.0 - he.alpha), T)
            count += dr.select(hit, 1, 0)
            t_acc = dr.select(hit, t_acc + pi.t + opts.advance_eps, t_acc)
            active = hit & (T >= opts.T_min)
            dr.eval(ids, T, count, t_acc, active)
            layers.append(ids)
            if not dr.any(active):
                break
        saturated = active  # still transmissive after K recorded hits
        used = len(layers)
        rays = dr.compress(count > 0)
        rh = dr.width(rays)
        block = max(used, 1)
        flat = dr.full(mi.UInt32, INVALID, max(rh, 1) * block)
        if rh > 0:
            slot = dr.arange(mi.UInt32, rh) * block
            for k, ids in enumerate(layers):
                dr.scatter(flat, dr.gather(mi.UInt32, ids, rays), slot + k)
        dr.eval(flat, saturated)
    return KBuffer(flat, rays, block, count, saturated, used)
