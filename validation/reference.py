"""Independent torch reference of the surfel renderer, from the 2DGS homogeneous-plane formulation.

Brute force over all surfels for every pixel, per-pixel depth sort, float32 or float64. Written from the 2DGS
paper's maths (Huang et al. 2024, §4: ray–splat intersection through the homogeneous planes of a pixel), not from
the Dr.Jit renderer: each surfel is the map H = P·[s_u t_u, s_v t_v, p; 0 0 1] from its local (u, v, 1) to
homogeneous pixel coordinates (P = K[R|t]); the pixel (x, y) defines the planes h_x = x·H₃ − H₁ and
h_y = y·H₃ − H₂ (rows of H), whose intersection h_x × h_y gives (u, v) in σ units; z = H₃·(u, v, 1).

The reference carries its own contract (``contract.py``: the 2DGS constants, ℓ from the raw intrinsics, cameras
as raw K / R / t) and imports nothing from ``lgs_mi``. Rules: ρ = min(u² + v², 2‖c − pixel‖²) with c the projected centre,
α = min(α_max, o·exp(−ρ/2)); a surfel is in a pixel's list when |u·s_u| ≤ E_u, |v·s_v| ≤ E_v (E = k(o)·max(s, ℓ), k(o) = min(3.33, sqrt(2 ln(o/α_min))))
and z ≥ near and α ≥ α_min; the list is sorted by z and cut to its first K entries; the
walk stops, excluding the entry, once T·(1 − α) < T_min. Outputs are composited with a sequential loop, as a
rasteriser does (no prefix sums), so the two implementations share no code path.
"""
from __future__ import annotations


import numpy as np
import torch

from . import contract
from .contract import RefCamera

SH_C0 = 0.28209479177387814


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """(N,4) quaternions w x y z → (N,3,3) rotation matrices."""
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], 1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], 1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1),
    ], 1)


def sh_to_rgb(sh: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Real SH of degree ≤ 3 (3DGS sign convention) evaluated in direction ``dirs`` (N,3); +0.5, clamp ≥ 0."""
    c = sh.shape[1]
    x, y, z = dirs.unbind(1)
    basis = [torch.full_like(x, SH_C0)]
    if c > 1:
        a = 0.4886025119029199
        basis += [-a * y, a * z, -a * x]
    if c > 4:
        basis += [1.0925484305920792 * x * y, -1.0925484305920792 * y * z,
                  0.31539156525252005 * (2 * z * z - x * x - y * y), -1.0925484305920792 * x * z,
                  0.5462742152960396 * (x * x - y * y)]
    if c > 9:
        basis += [-0.5900435899266435 * y * (3 * x * x - y * y), 2.890611442640554 * x * y * z,
                  -0.4570457994644658 * y * (4 * z * z - x * x - y * y),
                  0.3731763325901154 * z * (2 * z * z - 3 * x * x - 3 * y * y),
                  -0.4570457994644658 * x * (4 * z * z - x * x - y * y), 1.445305721320277 * z * (x * x - y * y),
                  -0.5900435899266435 * x * (x * x - 3 * y * y)]
    b = torch.stack(basis, 1)  # (N, C)
    return torch.clamp((b[:, :, None] * sh).sum(1) + 0.5, min=0.0)


def render_reference(params: dict, layers, camera: RefCamera, *, K: int = 32, background=(0.0, 0.0, 0.0),
                     near: float = contract.NEAR, alpha_max: float = contract.ALPHA_MAX, alpha_min: float = contract.ALPHA_MIN,
                     T_min: float = contract.T_MIN, lowpass: bool = True, lowpass_extent: float | None = None,
                     support_sigmas: float = contract.SUPPORT_SIGMAS, support_rule: str = contract.SUPPORT_RULE,
                     dist_near: float = contract.DIST_NEAR,
                     dist_far: float = contract.DIST_FAR, num_labels: int | None = None, return_active: bool = False) -> dict:
    """Render with torch. ``params``: tensors means (N,3), quats (N,4), log_scales (N,2), opacity_logits (N,),
    sh (N,C,3) (any dtype/requires_grad), optionally probe (N,2): a displacement of each centre by that many
    pixels in the image plane at the centre's depth (its gradient is the screen-space gradient densification
    reads). ``layers`` integer labels (N,). ``lowpass_extent`` None: ℓ by the contract's rule. Returns (H,W,C)
    tensors; with ``return_active`` also the (pixel, surfel) contribution set, the median surfel, saturated rays
    and the per-surfel largest weight ``max_weight`` (N,)."""
    if not isinstance(camera, RefCamera):
        raise TypeError("render_reference: camera must be a validation.contract.RefCamera (raw K, R, t)")
    means, quats, log_s, logit, sh = (params[k] for k in ("means", "quats", "log_scales", "opacity_logits", "sh"))
    dt = means.dtype
    n = means.shape[0]
    W, H = camera.width, camera.height
    if lowpass_extent is None:
        lowpass_extent = contract.lowpass_floor(means.detach().numpy(), camera)
    cam_c = torch.tensor(camera.eye, dtype=dt)
    if "probe" in params:
        Rw = torch.tensor(camera.R, dtype=dt)
        cz = ((means - cam_c) @ Rw[2]).detach()
        pr = params["probe"]
        means = means + (pr[:, :1] * cz[:, None] / float(camera.K[0, 0])) * Rw[0] \
            + (pr[:, 1:] * cz[:, None] / float(camera.K[1, 1])) * Rw[1]
    layers = torch.as_tensor(np.asarray(layers), dtype=torch.long)
    L = num_labels or int(layers.max()) + 1

    Rm = quat_to_rotmat(quats)
    tu, tv = Rm[:, :, 0], Rm[:, :, 1]
    nrm = torch.cross(tu, tv, dim=1)
    s = torch.exp(log_s)
    opac = torch.sigmoid(logit)
    rgb_s = sh_to_rgb(sh, torch.nn.functional.normalize(means - cam_c, dim=1))

    P = torch.tensor(camera.P, dtype=dt)  # 3x4 world → homogeneous pixels
    zeros = torch.zeros(n, 1, dtype=dt)
    ones = torch.ones(n, 1, dtype=dt)
    S2W = torch.stack([torch.cat([s[:, :1] * tu, zeros], 1), torch.cat([s[:, 1:] * tv, zeros], 1),
                       torch.cat([means, ones], 1)], 2)          # (N,4,3): columns map (u, v, 1)
    Hm = P[None] @ S2W                                           # (N,3,3), rows H1, H2, H3
    H1, H2, H3 = Hm[:, 0], Hm[:, 1], Hm[:, 2]

    ys, xs = torch.meshgrid(torch.arange(H, dtype=dt) + 0.5, torch.arange(W, dtype=dt) + 0.5, indexing="ij")
    px, py = xs.reshape(-1, 1, 1), ys.reshape(-1, 1, 1)          # (P,1,1)
    hx = px * H3[None] - H1[None]                                # (P,N,3)
    hy = py * H3[None] - H2[None]
    pt = torch.cross(hx, hy, dim=2)
    w_h = pt[..., 2]
    ok = w_h.abs() > 1e-30
    w_safe = torch.where(ok, w_h, torch.ones_like(w_h))
    u, v = pt[..., 0] / w_safe, pt[..., 1] / w_safe
    z = u * H3[None, :, 0] + v * H3[None, :, 1] + H3[None, :, 2]
    rho = u * u + v * v
    cz = H3[:, 2]
    if lowpass:
        c2d = torch.stack([H1[:, 2] / cz, H2[:, 2] / cz], 1)       # projected centre
        d2 = (px[..., 0] - c2d[None, :, 0]) ** 2 + (py[..., 0] - c2d[None, :, 1]) ** 2
        rho2d = torch.where(cz[None] > 1e-6, contract.FILTER_INV_SQUARE * d2, torch.full_like(d2, 1e30))
        rho = torch.minimum(rho, rho2d)
    raw_alpha = opac[None] * torch.exp(-0.5 * rho)
    alpha = torch.clamp(raw_alpha, max=alpha_max)
    if support_rule == "fixed":
        ext = support_sigmas * torch.clamp(s.detach(), min=lowpass_extent)
    elif support_rule == "opacity":
        # the largest ρ3D at which o·exp(−ρ/2) still reaches α_min, in σ units, at most support_sigmas
        k_o = torch.sqrt(torch.clamp(2.0 * torch.log(opac.detach() / alpha_min), min=0.0)).clamp(max=support_sigmas)
        ext = k_o[:, None] * torch.clamp(s.detach(), min=lowpass_extent)
    else:
        raise ValueError(f"render_reference: support_rule {support_rule!r}: 'opacity' or 'fixed'")
    xi, eta = (u * s[None, :, 0]).detach().abs(), (v * s[None, :, 1]).detach().abs()
    eu, ev = ext[None, :, 0], ext[None, :, 1]
    # the support octagon: the box |ξ| ≤ E_u, |η| ≤ E_v cut by the diamond |ξ|/E_u + |η|/E_v ≤ √2
    listed = ok & (xi <= eu) & (eta <= ev) & (xi * ev + eta * eu <= contract.OCTAGON_DIAMOND * eu * ev) \
        & (z.detach() >= near)

    # only entries that can contribute take one of the K places (α ≥ α_min)
    listed = listed & (alpha.detach() >= alpha_min)
    # per-pixel depth sort of the listed surfels, cut to K
    key = torch.where(listed, z.detach(), torch.full_like(z, float("inf")))
    # the walk needs no more places than the longest list (at most K)
    depth_k = max(1, min(K, n, int(listed.sum(1).max())))
    order = torch.argsort(key, dim=1)[:, :depth_k]
    g = lambda a: torch.gather(a, 1, order)
    a_k, z_k, lst_k = g(alpha), g(z), g(listed)
    sid = order
    nP = H * W
    T = torch.ones(nP, dtype=dt)
    done = torch.zeros(nP, dtype=torch.bool)
    C = torch.zeros(nP, 3, dtype=dt)
    A = torch.zeros(nP, dtype=dt)
    D = torch.zeros(nP, dtype=dt)
    Nn = torch.zeros(nP, 3, dtype=dt)
    M1 = torch.zeros(nP, dtype=dt)
    M2 = torch.zeros(nP, dtype=dt)
    dist = torch.zeros(nP, dtype=dt)
    med = torch.zeros(nP, dtype=dt)
    med_id = torch.full((nP,), -1, dtype=torch.long)
    lab = torch.zeros(nP, L, dtype=dt)
    active_set = torch.zeros(nP, n, dtype=torch.bool)
    max_w = torch.zeros(n, dtype=dt)
    # pixels whose discrete state float32 cannot settle: T before a hit within 1e-5 of 0.5 (which hit is the
    # median) or T·(1 − α) within 1e-8 of T_min (where the walk stops)
    amb_median = torch.zeros(nP, dtype=torch.bool)
    # ... or two listed hits within 1e-5 m in depth (float32 order, and the renderer's advance_eps merges them)
    zd = z_k.detach()
    amb_stop = torch.zeros(nP, dtype=torch.bool)
    if zd.shape[1] > 1:
        amb_stop = (((zd[:, 1:] - zd[:, :-1]).abs() < 1e-5) & lst_k[:, 1:] & lst_k[:, :-1]).any(1)
    eye = cam_c
    for k in range(order.shape[1]):
        j = sid[:, k]
        ak = a_k[:, k]
        use = lst_k[:, k] & ~done & (ak.detach() >= alpha_min)
        test_T = T * (1 - ak)
        stop = use & (test_T.detach() < T_min)
        amb_stop = amb_stop | (use & ((test_T.detach() - T_min).abs() < 1e-8))
        amb_median = amb_median | (use & ~stop & ((T.detach() - 0.5).abs() < 1e-5))
        done = done | stop
        use = use & ~stop
        wk = torch.where(use, T * ak, torch.zeros_like(ak))
        zk = z_k[:, k]
        C = C + wk[:, None] * rgb_s[j]
        # camera-facing normal: flip n towards the camera (same side for every ray of the camera)
        nj = nrm[j]
        facing = torch.where(((means[j] - eye) * nj).sum(1, keepdim=True) < 0, nj, -nj)
        Nn = Nn + wk[:, None] * facing
        D = D + wk * zk
        m = dist_far / (dist_far - dist_near) * (1 - dist_near / torch.where(zk > 1e-6, zk, torch.full_like(zk, 1e-6)))
        m = torch.where(use, m, torch.zeros_like(m))
        dist = dist + wk * (m * m * A + M2 - 2 * m * M1)
        M1 = M1 + wk * m
        M2 = M2 + wk * m * m
        A = A + wk
        is_med = use & (T.detach() > 0.5)
        med = torch.where(is_med, zk, med)
        med_id = torch.where(is_med, j, med_id)
        lab = lab + wk[:, None] * torch.nn.functional.one_hot(layers[j], L).to(dt)
        T = torch.where(use, T * (1 - ak), T)
        if return_active:
            active_set[torch.arange(nP)[use], j[use]] = True
            max_w = max_w.scatter_reduce(0, j[use], wk.detach()[use], reduce="amax")
    bg = torch.tensor(background, dtype=dt)
    out = {
        "rgb": (C + (1 - A)[:, None] * bg).reshape(H, W, 3),
        "alpha": A.reshape(H, W, 1),
        "depth": (D / torch.clamp(A, min=1e-10)).reshape(H, W, 1),
        "median_depth": med.reshape(H, W, 1),
        "normal": Nn.reshape(H, W, 3),
        "distortion": dist.reshape(H, W, 1),
        "labels": lab.reshape(H, W, L),
        "listed": lst_k.sum(1).reshape(H, W),
    }
    if return_active:
        out["active"] = active_set
        out["median_id"] = med_id
        out["max_weight"] = max_w
        out["clamped"] = (raw_alpha.detach() >= alpha_max) & listed   # (pixel, surfel) pairs at the α clamp
        out["ambiguous_median"] = amb_median.reshape(H, W)
        out["ambiguous"] = amb_stop.reshape(H, W)
        out["saturated"] = (lst_k.sum(1) >= K) & ~done & (T.detach() >= T_min)
    return out
