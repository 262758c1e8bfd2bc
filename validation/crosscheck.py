"""Renderer cross-check: Dr.Jit renderer vs the torch reference vs central finite differences (float64).

For each scene family and seed:

- **forward**: every output of one render against the reference, as a relative error max|Δ| / max|ref| per
  output (so a small output such as the distortion is held to the same standard as the colour);
- **gradients**: for each output separately, the gradient of a random linear functional of that output with
  respect to each parameter group (relative L2 error per (output, group) pair), Dr.Jit against the reference's
  autograd;
- **finite differences**: both gradients against central differences of the reference in float64, per (output,
  group), on a random subset of coordinates. A finite difference is only meaningful where the function is smooth: a
  coordinate whose ±h perturbation changes the discrete state (which (pixel, surfel) pairs contribute or sit at the α
  clamp, which surfel gives the median depth) is not used, and the number of such coordinates is reported;
- **surfel statistics** (what densification reads): the screen-space gradient ``grad2d`` per output against the
  reference's autograd of the same probe (a displacement of each centre by one pixel in the image plane at its
  depth), the per-surfel largest weight and the visibility set;
- family properties (K saturation counts, dual-sided flip, sub-pixel visibility, labels summing to alpha, margin
  proxies reused and re-sorted on the training path).

The reference builds its camera, ℓ and constants itself (``contract.py``); only the scene's own choices (K,
background, max_steps, proxy margin) are given to both sides. Each check's margin is error / tolerance.
"""
from __future__ import annotations

import json
import time

import numpy as np
import torch

from lgs_mi.backend import one_torch_thread
from lgs_mi.render.options import RenderOptions

from .reference import render_reference
from .scenes import FAMILIES, GROUPS

OUTPUTS = ("rgb", "alpha", "depth", "median_depth", "normal", "distortion", "labels")
# float32 (Dr.Jit) against float64 (reference). Measured worst cases over 3 seeds of every family
# (docs/validation.md) are at most 0.6x these, mostly below 0.3x. The distortion's one-pass form m²A + M2 − 2m·M1
# cancels in float32 (m ≈ 0.9 at 2.5 m), so it is looser by default; a scene's ``tol`` scales an output's
# tolerances where its distortion is exact (near_plane) or tiny (dense_overlap, opaque_stacks, training_path).
_PLAIN = ("rgb", "alpha", "depth", "median_depth", "normal", "labels")
TOL = {
    "forward": {**{k: 1e-4 for k in _PLAIN}, "distortion": 1e-2},
    "grad": {**{k: 5e-4 for k in _PLAIN}, "distortion": 1e-2},
    "reference_vs_fd": {**{k: 3e-4 for k in _PLAIN}, "distortion": 3e-4},
    "drjit_vs_fd": {**{k: 2e-3 for k in _PLAIN}, "distortion": 1e-2},
    "grad2d": {**{k: 5e-4 for k in _PLAIN}, "distortion": 1e-2},
    "max_weight": 5e-5,
}
# where a vector's norm is below this share of the output's largest group gradient, errors are taken relative to
# that floor instead (a group the output hardly depends on)
REL_FLOOR = 1e-3


def _concat_parts(parts):
    return {k: np.concatenate([p[k] for p in parts], 0) for k in parts[0]}


def _rel(a, b, floor: float = 1e-12):
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), floor))


def _tol(check: str, output: str | None = None, scale: dict | None = None) -> float:
    t = TOL[check]
    if not isinstance(t, dict):
        return t
    return t[output] * (1.0 if check == "reference_vs_fd" else (scale or {}).get(output, 1.0))


def _clouds(parts, grad: bool):
    import drjit as dr

    from lgs_mi.surfels import SurfelCloud
    clouds = [SurfelCloud.from_numpy(p["means"], p["quats"], p["log_scales"], p["opacity_logits"], sh=p["sh"],
                                     layers=p["layers"]) for p in parts]
    if grad:
        for c in clouds:
            for t in c.parameters().values():
                dr.enable_grad(t)
    return clouds


def run_scene(scene, fd_coords: int = 6, fd_h: float = 1e-6, seed: int = 0) -> dict:
    # the reference's tensors are small: one torch thread is 2-3x faster than two, and far faster beside other jobs
    with one_torch_thread():
        return _run_scene(scene, fd_coords, fd_h, seed)


def _run_scene(scene, fd_coords: int, fd_h: float, seed: int) -> dict:
    import drjit as dr
    import mitsuba as mi

    from lgs_mi.render import render

    opts = RenderOptions(**scene.options)
    parts = scene.moved or scene.parts
    allp = _concat_parts(parts)
    num_labels = int(allp["layers"].max()) + 1
    opts.num_labels = num_labels
    rng = np.random.default_rng(1000 + seed)
    H, W = scene.camera.height, scene.camera.width
    shapes = {"rgb": 3, "alpha": 1, "depth": 1, "median_depth": 1, "normal": 3, "distortion": 1,
              "labels": num_labels}
    weights = {k: rng.normal(size=(H, W, shapes[k])) for k in OUTPUTS}
    # pixels whose discrete state is a float32 tie (reference flags) leave the comparison of the outputs they change
    with torch.no_grad():
        amb = render_reference({g: torch.tensor(allp[g], dtype=torch.float64) for g in GROUPS}, allp["layers"],
                               scene.ref_camera, K=opts.K, background=tuple(opts.background), num_labels=num_labels,
                               return_active=True)
    amb_all, amb_med = amb["ambiguous"].numpy(), amb["ambiguous_median"].numpy() | amb["ambiguous"].numpy()
    keep = {k: ~(amb_med if k == "median_depth" else amb_all)[..., None] for k in OUTPUTS}
    for k in OUTPUTS:
        weights[k] = weights[k] * keep[k]
    first_stats = None
    if scene.moved:   # the training path: margin proxies built on the cloud, then reused after it moved
        render(_clouds(scene.parts, False), scene.camera, opts)

    # Dr.Jit: one render and backward pass per output
    g_dr, g2_dr, fwd = {}, {}, {}
    for k in OUTPUTS:
        clouds = _clouds(parts, True)
        out = render(clouds, scene.camera, opts)
        if first_stats is None:
            first_stats = dict(out.stats)
            fwd = {kk: out.numpy(kk).astype(np.float64) for kk in OUTPUTS}
            max_w = out.max_weights().astype(np.float64)
        # AllowNoGrad: an output that no parameter reaches (every ray missed) has zero gradients, not an error
        dr.backward(dr.sum(dr.ravel(getattr(out, k) * mi.TensorXf(weights[k].astype(np.float32)))),
                    flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
        g_dr[k] = {g: np.concatenate([np.asarray(dr.grad(getattr(c, g)).numpy(), np.float64).ravel() for c in clouds])
                   for g in GROUPS}
        g2_dr[k] = out.surfel_stats()["grad2d"].astype(np.float64)

    rkw = dict(K=opts.K, background=tuple(opts.background), num_labels=num_labels)

    def ref_eval(values: dict, grad: bool = False):
        P = {g: torch.tensor(values[g], dtype=torch.float64, requires_grad=grad) for g in GROUPS}
        if grad:
            P["probe"] = torch.zeros(len(values["means"]), 2, dtype=torch.float64, requires_grad=True)
        r = render_reference(P, values["layers"], scene.ref_camera, return_active=True, **rkw)
        return P, r, {k: (r[k] * torch.tensor(weights[k])).sum() for k in OUTPUTS}

    P, ref, lref = ref_eval(allp, grad=True)
    g_ref, g2_ref = {}, {}
    for k in OUTPUTS:
        gs = torch.autograd.grad(lref[k], [P[g] for g in GROUPS] + [P["probe"]], retain_graph=True,
                                 allow_unused=True)
        g_ref[k] = {g: (np.zeros(allp[g].size) if t is None else t.numpy().ravel().copy())
                    for g, t in zip(GROUPS, gs[:-1])}
        g2_ref[k] = np.zeros(len(allp["means"])) if gs[-1] is None else np.linalg.norm(gs[-1].numpy(), axis=1)

    res = {"scene": scene.name, "seed": seed, "tol_scale": dict(scene.tol), "ambiguous_pixels": int((amb_all | amb_med).sum()), "forward": {}, "grad": {}, "reference_vs_fd": {}, "drjit_vs_fd": {},
           "grad2d": {}, "stats": first_stats, "fd_used": 0, "fd_excluded": 0}
    for k in OUTPUTS:
        r = ref[k].detach().numpy()
        res["forward"][k] = float((np.abs(fwd[k] - r) * keep[k]).max() / max(np.abs(r).max(), 1e-12))
        scale = max(np.linalg.norm(g_ref[k][g]) for g in GROUPS)
        for g in GROUPS:
            res["grad"][f"{k}/{g}"] = _rel(g_dr[k][g], g_ref[k][g], REL_FLOOR * scale + 1e-12)
        vis = max_w > 0
        res["grad2d"][k] = _rel(g2_dr[k][vis], g2_ref[k][vis], REL_FLOOR * max(g2_ref[k].max(), 0) + 1e-12)
    mw_ref = ref["max_weight"].numpy()
    res["max_weight"] = float(np.abs(max_w - mw_ref).max())
    res["visible_mismatch"] = int(((max_w > 0) != (mw_ref > 0))[np.maximum(max_w, mw_ref) > 1e-5].sum())

    base_active, base_med, base_clamped = ref["active"], ref["median_id"], ref["clamped"]
    fd_rows = {k: {g: ([], [], []) for g in GROUPS} for k in OUTPUTS}
    for g in GROUPS:
        flat = allp[g].ravel()
        score = sum(np.abs(g_ref[k][g]) / max(np.abs(g_ref[k][g]).max(), 1e-30) for k in OUTPUTS)
        cand = np.nonzero(score > 1e-3)[0]
        picked = rng.choice(cand, size=min(fd_coords, len(cand)), replace=False) if len(cand) else []
        for c in picked:
            vals = []
            for sgn in (1, -1):
                pert = dict(allp)
                arr = flat.copy()
                arr[c] += sgn * fd_h
                pert[g] = arr.reshape(allp[g].shape)
                with torch.no_grad():
                    _, r2, l2 = ref_eval(pert)
                if not (torch.equal(r2["active"], base_active) and torch.equal(r2["median_id"], base_med)
                        and torch.equal(r2["clamped"], base_clamped)):
                    break
                vals.append({k: float(l2[k]) for k in OUTPUTS})
            if len(vals) < 2:
                res["fd_excluded"] += 1
                continue
            res["fd_used"] += 1
            for k in OUTPUTS:
                fd, an, dj = fd_rows[k][g]
                fd.append((vals[0][k] - vals[1][k]) / (2 * fd_h))
                an.append(g_ref[k][g][c])
                dj.append(g_dr[k][g][c])
    for k in OUTPUTS:
        scale = max(np.linalg.norm(g_ref[k][g]) for g in GROUPS) / np.sqrt(max(allp["means"].size, 1))
        for g in GROUPS:
            fd, an, dj = (np.array(v) for v in fd_rows[k][g])
            if len(fd) == 0:
                res["reference_vs_fd"][f"{k}/{g}"] = res["drjit_vs_fd"][f"{k}/{g}"] = None
                continue
            floor = REL_FLOOR * scale * np.sqrt(len(fd)) + 1e-12
            res["reference_vs_fd"][f"{k}/{g}"] = _rel(an, fd, floor)
            res["drjit_vs_fd"][f"{k}/{g}"] = _rel(dj, fd, floor)

    res["extra"] = _family_checks(scene, parts, fwd, max_w, ref, opts, first_stats)
    return res


def _family_checks(scene, parts, fwd, max_w, ref, opts, stats) -> dict:
    """Properties specific to a family, beyond agreement with the reference."""
    from lgs_mi.render import render
    from lgs_mi.surfels import SurfelCloud
    extra = {}
    if scene.name == "dense_overlap":
        extra["saturated_rays_drjit"] = stats["saturated_rays"]
        extra["saturated_rays_reference"] = int(ref["saturated"].sum())
        extra["pass"] = extra["saturated_rays_drjit"] == extra["saturated_rays_reference"] and \
            extra["saturated_rays_drjit"] > 0
    elif scene.name == "facing_away":
        p = parts[0]
        q = p["quats"].copy()
        w, x, y, z = q[0] / np.linalg.norm(q[0])
        # q ⊗ (0, 1, 0, 0): rotate 180° about the surfel's own t_u axis, so its normal flips
        q[0] = [-x, w, z, -y]
        flipped = SurfelCloud.from_numpy(p["means"], q, p["log_scales"], p["opacity_logits"], sh=p["sh"],
                                         layers=p["layers"])
        o2 = render(flipped, scene.camera, opts)
        diffs = {k: float(np.abs(o2.numpy(k) - fwd[k]).max()) for k in ("rgb", "alpha", "depth", "normal")}
        P = scene.ref_camera.P
        h = P @ np.append(p["means"][0], 1.0)
        i, j = int(h[0] / h[2]), int(h[1] / h[2])
        nrm = fwd["normal"][j, i]
        to_cam = scene.ref_camera.eye - p["means"][0]
        extra.update({"flip_max_diff": max(diffs.values()), "normal_dot_to_camera": float(nrm @ to_cam),
                      "centre_alpha": float(fwd["alpha"][j, i, 0])})
        extra["pass"] = extra["flip_max_diff"] <= 1e-5 and extra["normal_dot_to_camera"] > 0 and \
            extra["centre_alpha"] > 0.05
    elif scene.name == "subpixel":
        m = _concat_parts(parts)["means"]
        h = np.c_[m, np.ones(len(m))] @ scene.ref_camera.P.T
        uv, z = h[:, :2] / h[:, 2:], h[:, 2]
        cam = scene.ref_camera
        inside = (z > 0.2) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        extra["in_view"] = int(inside.sum())
        extra["visible"] = int((max_w > 0)[inside].sum())
        extra["pass"] = extra["visible"] >= 0.9 * extra["in_view"]
    elif scene.name == "three_layers":
        extra["labels_sum_minus_alpha"] = float(np.abs(fwd["labels"].sum(-1, keepdims=True) - fwd["alpha"]).max())
        extra["pass"] = extra["labels_sum_minus_alpha"] < 1e-5
    elif scene.name == "training_path":
        extra["proxy_reused"] = bool(stats["proxy_reused"])
        extra["resorted_rays"] = int(stats["resorted_rays"])
        extra["pass"] = extra["proxy_reused"] and extra["resorted_rays"] > 0
    return extra


NUMERIC = ("forward", "grad", "reference_vs_fd", "drjit_vs_fd", "grad2d")


def margins(r: dict) -> dict:
    """Per check: (worst error / tolerance, where). Margin > 1 fails."""
    out = {}
    for check in NUMERIC:
        worst = (0.0, "")
        for key, v in r[check].items():
            if v is None:
                continue
            m = v / _tol(check, key.split("/")[0], r["tol_scale"])
            worst = max(worst, (m, key))
        out[check] = worst
    out["max_weight"] = (r["max_weight"] / TOL["max_weight"], "")
    return out


def check_result(r: dict) -> dict:
    """Pass/fail per check for one scene result."""
    ok = {c: m <= 1.0 for c, (m, _) in margins(r).items()}
    ok["visible"] = r["visible_mismatch"] == 0
    ok["ambiguous"] = r["ambiguous_pixels"] <= 0.02 * r["stats"]["rays"]
    ok["fd_coverage"] = r["fd_used"] >= 0.5 * (r["fd_used"] + r["fd_excluded"]) and r["fd_used"] > 0
    ok["family"] = r["extra"].get("pass", True)
    return ok


def run(families=None, seeds=(0, 1, 2), fd_coords: int = 6, progress=print) -> dict:
    from lgs_mi import backend
    backend.init()
    families = list(families or FAMILIES)
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        raise ValueError(f"unknown scene families {unknown}; choose from {sorted(FAMILIES)}")
    t0 = time.perf_counter()
    summary = {"tolerances": TOL, "families": {}, "variant": backend.variant()}
    for fam in families:
        per_seed = []
        for s in seeds:
            r = run_scene(FAMILIES[fam](s), fd_coords=fd_coords, seed=s)
            r["ok"] = check_result(r)
            r["margins"] = margins(r)
            per_seed.append(r)
            if progress:
                progress(f"  {fam:17s} seed {s}: {'pass' if all(r['ok'].values()) else 'FAIL'}")
        agg = {"seeds": list(seeds), "runs": per_seed,
               "margins": {c: max(r["margins"][c] for r in per_seed) for c in per_seed[0]["margins"]},
               "fd_used": sum(r["fd_used"] for r in per_seed), "fd_excluded": sum(r["fd_excluded"] for r in per_seed),
               "pass": all(all(r["ok"].values()) for r in per_seed)}
        summary["families"][fam] = agg
    summary["pass"] = all(f["pass"] for f in summary["families"].values())
    summary["elapsed_s"] = time.perf_counter() - t0
    return summary


def format_table(summary: dict) -> str:
    lines = [f"{'family':17s} {'check':16s} {'margin':>8s}  worst at (margin = error / tolerance; > 1 fails)",
             "-" * 84]
    for fam, a in summary["families"].items():
        for check, (m, where) in a["margins"].items():
            lines.append(f"{fam:17s} {check:16s} {m:8.3f}  {where}{'' if m <= 1 else '  << FAIL'}")
        extras = [r["extra"] for r in a["runs"] if r["extra"]]
        ex = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in
                       (extras[0].items() if extras else ()) if k != "pass")
        lines.append(f"{fam:17s} {'FD coords used':16s} {a['fd_used']:8d}  excluded (non-smooth): {a['fd_excluded']}"
                     + (f"; {ex}" if ex else ""))
        lines.append(f"{fam:17s} {'=> ' + ('PASS' if a['pass'] else 'FAIL')}")
    lines.append(f"overall: {'PASS' if summary['pass'] else 'FAIL'} in {summary['elapsed_s']:.1f} s "
                 f"({summary['variant']})")
    return "\n".join(lines)


def write_json(summary: dict, path) -> None:
    from pathlib import Path
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=1, default=float))
