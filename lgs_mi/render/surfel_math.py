"""The surfel maths shared by the tracer (no AD) and the compositor (AD): per-surfel frames for one camera
and the exact ray–plane evaluation of a batch of (ray, surfel) hits.

Notation (DESIGN §3): centre p, tangents t_u, t_v (first two columns of R(q)), normal n, scales s_u, s_v,
opacity o. For a ray o + t·d: t = ((p − o)·n)/(d·n), x = o + t·d, ξ = (x − p)·t_u, η = (x − p)·t_v,
ρ3D = (ξ/s_u)² + (η/s_v)², ρ2D = 2‖π(p) − pixel‖² (screen-space low-pass), ρ = min(ρ3D, ρ2D),
α = min(α_max, o·exp(−ρ/2)), kept where α ≥ α_min, (ξ, η) lies in the support octagon (|ξ| ≤ E_u, |η| ≤ E_v,
|ξ|/E_u + |η|/E_v ≤ √2) and z ≥ near.
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

# the support octagon: |ξ| ≤ E_u, |η| ≤ E_v and |ξ|/E_u + |η|/E_v ≤ √2 (it circumscribes the ellipse of half-axes E)
OCTAGON_DIAMOND = 1.4142135623730951


def in_support(a, b, eu, ev, tol: float = 1.0, octagon: bool = True):
    """Whether in-plane offsets a = |ξ|, b = |η| lie in the support octagon of half-extents (eu, ev), grown by the
    factor ``tol`` (``octagon=False``: in its box only). The one rule of ``eval_hits`` and of margin reuse
    (``proxies.contains``); written without division, so a zero extent (a surfel below α_min) admits only its centre."""
    ok = (a <= eu * tol) & (b <= ev * tol)
    if octagon:
        ok &= a * ev + b * eu <= OCTAGON_DIAMOND * eu * ev * tol
    return ok

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


@dataclass
class SurfelFrame:
    """Per-surfel quantities for one camera (arrays of length N)."""
    p: mi.Point3f
    tu: mi.Vector3f
    tv: mi.Vector3f
    n: mi.Vector3f
    s: mi.Vector2f
    opacity: mi.Float
    color: mi.Color3f
    c2d: mi.Point2f       # projected centre, pixels (centres at +0.5)
    cz: mi.Float          # camera-space depth of the centre
    extent: mi.Vector2f   # proxy half-extents E_u, E_v (metres), detached
    layer: mi.UInt32

    def detached(self) -> "SurfelFrame":
        return SurfelFrame(*[dr.detach(getattr(self, f)) if f != "layer" else self.layer
                             for f in self.__dataclass_fields__])


def quat_to_frame(q: mi.Vector4f):
    """Unit-normalised (w, x, y, z) quaternion → columns t_u, t_v, n of its rotation matrix."""
    q = q / dr.norm(q)
    w, x, y, z = q.x, q.y, q.z, q.w
    tu = mi.Vector3f(1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y))
    tv = mi.Vector3f(2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x))
    n = mi.Vector3f(2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
    return tu, tv, n


def eval_sh(sh_flat: mi.Float, coeffs: int, dirs: mi.Vector3f, count: int) -> mi.Color3f:
    """3DGS colour: SH(dir)·c + 0.5, clamped at 0. ``sh_flat`` is (N, coeffs, 3) row-major."""
    base = dr.arange(mi.UInt32, count) * coeffs
    c = lambda i: dr.gather(mi.Color3f, sh_flat, base + i)
    res = SH_C0 * c(0)
    if coeffs > 1:
        x, y, z = dirs.x, dirs.y, dirs.z
        res += -SH_C1 * y * c(1) + SH_C1 * z * c(2) - SH_C1 * x * c(3)
        if coeffs > 4:
            xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
            res += (SH_C2[0] * xy * c(4) + SH_C2[1] * yz * c(5) + SH_C2[2] * (2 * zz - xx - yy) * c(6)
                    + SH_C2[3] * xz * c(7) + SH_C2[4] * (xx - yy) * c(8))
            if coeffs > 9:
                res += (SH_C3[0] * y * (3 * xx - yy) * c(9) + SH_C3[1] * xy * z * c(10)
                        + SH_C3[2] * y * (4 * zz - xx - yy) * c(11)
                        + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * c(12)
                        + SH_C3[4] * x * (4 * zz - xx - yy) * c(13) + SH_C3[5] * z * (xx - yy) * c(14)
                        + SH_C3[6] * x * (xx - 3 * yy) * c(15))
    return dr.maximum(res + 0.5, 0.0)


def surfel_frame(cloud, camera, extent_floor: float, opts, probe: mi.Vector2f | None = None) -> SurfelFrame:
    """Activate the cloud's parameters for ``camera``.

    ``probe`` (N×2, zero-valued, grad-enabled) displaces each centre by one pixel per unit in the image plane
    at the centre's depth, so that its gradient is the screen-space positional gradient used by
    densification (pixels).
    """
    n_s = len(cloud)
    p = dr.unravel(mi.Point3f, cloud.means.array)
    op = lambda v: dr.opaque(mi.Float, float(v))   # runtime constants: kernels are reused across cameras
    right, down, fwd = (mi.Vector3f(*[op(v) for v in camera.c2w[:3, i]]) for i in range(3))
    eye = mi.Point3f(*[op(v) for v in camera.center])
    fx, fy, cx, cy = op(camera.fx), op(camera.fy), op(camera.cx), op(camera.cy)
    cz = dr.dot(p - eye, fwd)
    if probe is not None:
        czd = dr.detach(cz)
        p = mi.Point3f(p + right * (probe.x * czd / fx) + down * (probe.y * czd / fy))
        cz = dr.dot(p - eye, fwd)
    rel = p - eye
    cx_cam = dr.dot(rel, right)
    cy_cam = dr.dot(rel, down)
    safe_z = dr.select(dr.abs(cz) > 1e-12, cz, 1e-12)
    c2d = mi.Point2f(fx * cx_cam / safe_z + cx, fy * cy_cam / safe_z + cy)
    tu, tv, n = quat_to_frame(dr.unravel(mi.Vector4f, cloud.quats.array))
    s = dr.exp(dr.unravel(mi.Vector2f, cloud.log_scales.array))
    opacity = dr.rcp(1 + dr.exp(-cloud.opacity_logits.array))
    dirs = dr.normalize(rel)
    color = eval_sh(cloud.sh.array, int(cloud.sh.shape[1]), dirs, n_s)
    extent = proxy_extent(dr.detach(s), op(extent_floor), opts, dr.detach(opacity))
    return SurfelFrame(p, tu, tv, n, s, opacity, color, c2d, cz, extent, cloud.layers)


def proxy_extent(sd: mi.Vector2f, floor, opts, opacity: mi.Float | None = None) -> mi.Vector2f:
    """Proxy half-extents k·max(s, ℓ) (detached inputs): k = ``support_sigmas``, or with ``opacity`` and
    ``support_rule="opacity"`` k(o) = min(support_sigmas, sqrt(2 ln(o/α_min))) — α = o·exp(−ρ/2) ≥ α_min needs
    ρ ≤ 2 ln(o/α_min), so beyond k(o) σ a hit could not contribute (0 for o ≤ α_min)."""
    k = opts.support_sigmas
    if opacity is not None and opts.support_rule == "opacity":
        k = dr.minimum(k, dr.sqrt(dr.maximum(2.0 * dr.log(opacity / opts.alpha_min), 0.0)))
    return k * dr.maximum(sd, floor)


@dataclass
class HitEval:
    alpha: mi.Float       # α after clamp, 0 where the hit does not contribute
    z: mi.Float           # camera-space depth of the intersection
    n_facing: mi.Vector3f  # unit normal flipped towards the camera
    contrib: mi.Bool


def slot_frame(S: SurfelFrame, ids: mi.UInt32, valid: mi.Bool) -> SurfelFrame:
    """The frame of the surfel in each slot (one lane per (ray, hit)): plain gathers. Their adjoint is a float
    scatter-add whose order follows the thread schedule; the compositor's differentiable path uses
    ``gather.exact_slot_frame`` instead, whose adjoint sums in fixed point (same forward values)."""
    g = lambda a: dr.gather(type(a), a, ids, valid)
    return SurfelFrame(*[g(getattr(S, f)) for f in S.__dataclass_fields__])


def eval_hits(Sg: SurfelFrame, valid: mi.Bool, o: mi.Point3f, d: mi.Vector3f, pix: mi.Point2f,
              fwd: tuple, opts, support_tol: float = 1e-3) -> HitEval:
    """Exact ray–plane evaluation of hits (one per lane); ``Sg`` holds each lane's surfel (``slot_frame``),
    ``fwd`` is the camera's forward axis (3 floats).

    (Python floats rather than a width-1 Dr.Jit vector: such a vector shared between kernels of different
    widths was seen to be broadcast in place by ``dr.select`` in Dr.Jit 1.5.)
    """
    p, tu, tv, n, s, op, ext = Sg.p, Sg.tu, Sg.tv, Sg.n, Sg.s, Sg.opacity, Sg.extent
    denom = dr.dot(d, n)
    ok = valid & (dr.abs(denom) > 1e-12)
    denom = dr.select(ok, denom, 1.0)
    po = p - o
    t = dr.dot(po, n) / denom
    x_rel = t * d - po  # x − p
    xi = dr.dot(x_rel, tu)
    eta = dr.dot(x_rel, tv)
    s_safe = dr.select(ok, s, 1.0)
    rho = dr.square(xi / s_safe.x) + dr.square(eta / s_safe.y)
    if opts.lowpass:
        c2d, cz = Sg.c2d, Sg.cz
        rho2d = opts.lowpass_inv_square * dr.squared_norm(pix - c2d)
        rho = dr.minimum(rho, dr.select(cz > 1e-6, rho2d, 1e30))
    alpha = dr.minimum(opts.alpha_max, op * dr.exp(-0.5 * rho))
    z = t * (d.x * fwd[0] + d.y * fwd[1] + d.z * fwd[2])
    inside = in_support(dr.abs(dr.detach(xi)), dr.abs(dr.detach(eta)), ext.x, ext.y, 1 + support_tol)
    contrib = ok & inside & (t > 0) & (dr.detach(z) >= opts.near) & (dr.detach(alpha) >= opts.alpha_min)
    alpha = dr.select(contrib, alpha, 0.0)
    n_facing = dr.select(denom < 0, n, -n)
    return HitEval(alpha, z, n_facing, contrib)
