"""Pass 2 (AD): vectorised front-to-back compositing of every recorded hit.

Slots are laid out ray-major in blocks of B = ``KBuffer.block``. Per slot the exact intersection is recomputed
from the parameters (``eval_hits``), and with a_k = log(1 − α_k):

    T_k = exp(Σ_{j<k} a_j)           (exclusive block prefix sum)
    w_k = T_k·α_k  where T_k·(1 − α_k) ≥ T_min, else 0   (2DGS stop rule; monotone, so a prefix is kept)

and every output is a block sum of w_k times a per-hit quantity:
rgb = Σ w c + (1 − Σ w)·bg; alpha = Σ w; depth = Σ w z / alpha; normal = Σ w n_facing;
median = z of the last hit with T_k > 0.5; distortion = Σ_i w_i Σ_{j<i} w_j (m_i − m_j)² with
m = f/(f−n)·(1 − n/z), evaluated as Σ_i w_i (m_i² A_i + M2_i − 2 m_i M1_i) from exclusive prefix sums
A = Σ w, M1 = Σ w m, M2 = Σ w m²; labels_l = Σ w [layer = l].
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

from .gather import exact_slot_frame
from .surfel_math import SurfelFrame, eval_hits, slot_frame
from .tracer import INVALID, KBuffer


def composite(S: SurfelFrame, kb: KBuffer, o: mi.Point3f, d: mi.Vector3f, pix: mi.Point2f, fwd: tuple,
              bg: mi.Color3f, num_labels: int, opts) -> dict:
    B = kb.block
    nslot = dr.width(kb.ids)
    slot = dr.arange(mi.UInt32, nslot)
    ray_h = slot // B            # index into the compacted ray list
    k_in_ray = slot % B
    ray = dr.gather(mi.UInt32, kb.rays, ray_h)
    valid = kb.ids != INVALID
    ids = dr.select(valid, kb.ids, 0)
    d_s = dr.gather(mi.Vector3f, d, ray)
    pix_s = dr.gather(mi.Point2f, pix, ray)
    o_s = dr.gather(mi.Point3f, o, ray)
    Sg = (exact_slot_frame if opts.deterministic else slot_frame)(S, ids, valid)
    he = eval_hits(Sg, valid, o_s, d_s, pix_s, fwd, opts)
    alpha = he.alpha
    log1m = dr.log(1.0 - alpha)
    T_before = dr.exp(dr.block_prefix_sum(log1m, B, exclusive=True))
    include = dr.detach(T_before * (1.0 - alpha)) >= opts.T_min
    w = dr.select(include, T_before * alpha, 0.0)

    bsum = lambda x: dr.block_sum(x, B)
    col = Sg.color
    a_sum = bsum(w)
    rgb = mi.Color3f(bsum(w * col.x), bsum(w * col.y), bsum(w * col.z)) + (1.0 - a_sum) * bg
    z = he.z
    wz = bsum(w * z)
    depth = wz / dr.maximum(a_sum, 1e-10)
    nf = he.n_facing
    normal = mi.Vector3f(bsum(w * nf.x), bsum(w * nf.y), bsum(w * nf.z))

    # median depth: the last contributing hit whose T before it exceeds 0.5
    cand = (dr.detach(w) > 0) & (dr.detach(T_before) > 0.5)
    last = dr.block_reduce(dr.ReduceOp.Max, dr.select(cand, k_in_ray + 1, 0), B)
    is_med = cand & (dr.gather(mi.UInt32, last, ray_h) == k_in_ray + 1)
    median = bsum(dr.select(is_med, z, 0.0))

    # 2DGS distortion on NDC-like depth
    zn, zf = opts.dist_near, opts.dist_far
    m = (zf / (zf - zn)) * (1.0 - zn / dr.select(z > 1e-6, z, 1e-6))
    m = dr.select(w > 0, m, 0.0)
    A = dr.block_prefix_sum(w, B, exclusive=True)
    M1 = dr.block_prefix_sum(w * m, B, exclusive=True)
    M2 = dr.block_prefix_sum(w * m * m, B, exclusive=True)
    distortion = bsum(w * (m * m * A + M2 - 2.0 * m * M1))

    layer = Sg.layer
    labels = [bsum(dr.select(layer == l, w, 0.0)) for l in range(num_labels)]

    # per-surfel max blending weight (for pruning / visibility), detached
    n_s = dr.width(S.opacity)
    max_w = dr.zeros(mi.Float, n_s)
    dr.scatter_reduce(dr.ReduceOp.Max, max_w, dr.detach(w), ids, valid & (dr.detach(w) > 0))
    T_final = 1.0 - dr.detach(a_sum)
    return {"rgb": rgb, "alpha": a_sum, "depth": depth, "median_depth": median, "normal": normal,
            "distortion": distortion, "labels": labels, "max_weight": max_w, "T_final": T_final}
