"""Renderer cross-check: Dr.Jit renderer vs the torch reference vs central finite differences (float64).

For each scene family and seed: every output of one render is compared (max abs error), the gradient of a
random linear functional of all outputs with respect to each parameter group is compared (relative L2 error),
and both gradients are compared with central finite differences of the reference in float64 on a random subset
of coordinates. A finite difference is only meaningful where the function is smooth: a coordinate whose ±h
perturbation changes the discrete state (which (pixel, surfel) pairs contribute, which surfel gives the median
depth) is not used, and the number of such coordinates is reported.
"""
from __future__ import annotations

import json
import time

import numpy as np
import torch

from lgs_mi.render.options import RenderOptions

from .reference import render_reference
from .scenes import FAMILIES, GROUPS

OUTPUTS = ("rgb", "alpha", "depth", "median_depth", "normal", "distortion", "labels")
TOL = {"forward_max_abs": 1e-4, "grad_rel_l2_vs_reference": 1e-3, "reference_rel_l2_vs_fd": 1e-4,
       "drjit_rel_l2_vs_fd": 1e-3}


def _concat_parts(parts):
    return {k: np.concatenate([p[k] for p in parts], 0) for k in parts[0]}


def _ref_kwargs(opts: RenderOptions, floor: float, num_labels: int) -> dict:
    bg = opts.background
    return dict(K=opts.K, background=tuple(bg), near=opts.near, alpha_max=opts.alpha_max, alpha_min=opts.alpha_min,
                T_min=opts.T_min, lowpass=opts.lowpass, lowpass_extent=floor, support_sigmas=opts.support_sigmas,
                dist_near=opts.dist_near, dist_far=opts.dist_far, num_labels=num_labels)


def _rel(a, b):
    nb = np.linalg.norm(b)
    if nb < 1e-12:
        return float(np.linalg.norm(a - b))
    return float(np.linalg.norm(a - b) / nb)


def run_scene(scene, fd_coords: int = 6, fd_h: float = 1e-6, seed: int = 0) -> dict:
    import drjit as dr
    import mitsuba as mi

    from lgs_mi.render import render
    from lgs_mi.surfels import SurfelCloud

    opts = RenderOptions(**scene.options)
    allp = _concat_parts(scene.parts)
    num_labels = int(allp["layers"].max()) + 1
    opts.num_labels = num_labels
    clouds = [SurfelCloud.from_numpy(p["means"], p["quats"], p["log_scales"], p["opacity_logits"], sh=p["sh"],
                                     layers=p["layers"]) for p in scene.parts]
    for c in clouds:
        for t in c.parameters().values():
            dr.enable_grad(t)
    out = render(clouds, scene.camera, opts)
    floor = out.stats["lowpass_extent"]
    rkw = _ref_kwargs(opts, floor, num_labels)
    rng = np.random.default_rng(1000 + seed)
    weights = {k: rng.normal(size=out.numpy(k).shape) for k in OUTPUTS}

    loss = mi.Float(0.0)
    for k in OUTPUTS:
        loss += dr.sum(dr.ravel(getattr(out, k) * mi.TensorXf(weights[k].astype(np.float32))))
    dr.backward(loss)
    g_dr = {g: np.concatenate([np.asarray(dr.grad(getattr(c, g)).numpy(), np.float64).ravel() for c in clouds])
            for g in GROUPS}

    def ref_eval(values: dict, grad: bool = False, active: bool = False):
        P = {g: torch.tensor(values[g], dtype=torch.float64, requires_grad=grad) for g in GROUPS}
        r = render_reference(P, values["layers"], scene.camera, return_active=active, **rkw)
        l = sum((r[k] * torch.tensor(weights[k])).sum() for k in OUTPUTS)
        return P, r, l

    P, ref, lref = ref_eval(allp, grad=True, active=True)
    lref.backward()
    g_ref = {g: P[g].grad.numpy().ravel().copy() for g in GROUPS}

    res = {"scene": scene.name, "seed": seed, "forward": {}, "grad_vs_reference": {}, "reference_vs_fd": {},
           "drjit_vs_fd": {}, "stats": out.stats, "fd_used": 0, "fd_excluded": 0}
    for k in OUTPUTS:
        res["forward"][k] = float(np.abs(out.numpy(k) - ref[k].detach().numpy()).max())
    for g in GROUPS:
        res["grad_vs_reference"][g] = _rel(g_dr[g], g_ref[g])

    base_active, base_med = ref["active"], ref["median_id"]
    for g in GROUPS:
        flat = allp[g].ravel()
        mag = np.abs(g_ref[g])
        cand = np.nonzero(mag > 1e-3 * max(mag.max(), 1e-30))[0]
        if len(cand) == 0:
            res["reference_vs_fd"][g] = res["drjit_vs_fd"][g] = None
            continue
        picked = rng.choice(cand, size=min(fd_coords, len(cand)), replace=False)
        fd, an, dj = [], [], []
        for c in picked:
            vals = []
            smooth = True
            for sgn in (1, -1):
                pert = dict(allp)
                arr = flat.copy()
                arr[c] += sgn * fd_h
                pert[g] = arr.reshape(allp[g].shape)
                with torch.no_grad():
                    _, r2, l2 = ref_eval(pert, active=True)
                if not (torch.equal(r2["active"], base_active) and torch.equal(r2["median_id"], base_med)):
                    smooth = False
                    break
                vals.append(float(l2))
            if not smooth:
                res["fd_excluded"] += 1
                continue
            res["fd_used"] += 1
            fd.append((vals[0] - vals[1]) / (2 * fd_h))
            an.append(g_ref[g][c])
            dj.append(g_dr[g][c])
        if fd:
            res["reference_vs_fd"][g] = _rel(np.array(an), np.array(fd))
            res["drjit_vs_fd"][g] = _rel(np.array(dj), np.array(fd))
        else:
            res["reference_vs_fd"][g] = res["drjit_vs_fd"][g] = None

    res["extra"] = _family_checks(scene, clouds, out, ref, opts)
    return res


def _family_checks(scene, clouds, out, ref, opts) -> dict:
    """Properties specific to a family, beyond agreement with the reference."""
    from lgs_mi.render import render
    from lgs_mi.surfels import SurfelCloud
    extra = {}
    if scene.name == "dense_overlap":
        extra["saturated_rays_drjit"] = out.stats["saturated_rays"]
        extra["saturated_rays_reference"] = int(ref["saturated"].sum())
        extra["pass"] = extra["saturated_rays_drjit"] == extra["saturated_rays_reference"] and \
            extra["saturated_rays_drjit"] > 0
    elif scene.name == "facing_away":
        p = scene.parts[0]
        q = p["quats"].copy()
        w, x, y, z = q[0] / np.linalg.norm(q[0])
        # q ⊗ (0, 1, 0, 0): rotate 180° about the surfel's own t_u axis, so its normal flips
        q[0] = [-x, w, z, -y]
        flipped = SurfelCloud.from_numpy(p["means"], q, p["log_scales"], p["opacity_logits"], sh=p["sh"],
                                         layers=p["layers"])
        o2 = render(flipped, scene.camera, opts)
        diffs = {k: float(np.abs(o2.numpy(k) - out.numpy(k)).max()) for k in ("rgb", "alpha", "depth", "normal")}
        uv, _ = scene.camera.project(p["means"][:1])
        i, j = int(uv[0, 0]), int(uv[0, 1])
        nrm = out.numpy("normal")[j, i]
        to_cam = scene.camera.center - p["means"][0]
        extra.update({"flip_max_diff": max(diffs.values()), "normal_dot_to_camera": float(nrm @ to_cam),
                      "centre_alpha": float(out.numpy("alpha")[j, i, 0])})
        extra["pass"] = extra["flip_max_diff"] <= 1e-5 and extra["normal_dot_to_camera"] > 0 and \
            extra["centre_alpha"] > 0.05
    elif scene.name == "subpixel":
        st = out.surfel_stats()
        uv, z = scene.camera.project(_concat_parts(scene.parts)["means"])
        inside = (z > opts.near) & (uv[:, 0] >= 0) & (uv[:, 0] < scene.camera.width) & (uv[:, 1] >= 0) & \
            (uv[:, 1] < scene.camera.height)
        extra["in_view"] = int(inside.sum())
        extra["visible"] = int(st["visible"][inside].sum())
        extra["with_screen_gradient"] = int((st["grad2d"][inside] > 0).sum())
        extra["pass"] = extra["visible"] >= 0.9 * extra["in_view"] and extra["with_screen_gradient"] >= 0.9 * extra["in_view"]
    elif scene.name == "two_layers":
        lab = out.numpy("labels")
        extra["labels_sum_minus_alpha"] = float(np.abs(lab.sum(-1, keepdims=True) - out.numpy("alpha")).max())
        extra["pass"] = extra["labels_sum_minus_alpha"] < 1e-5
    return extra


def check_result(r: dict) -> dict:
    """Pass/fail per check for one scene result."""
    ok = {}
    ok["forward"] = all(v <= TOL["forward_max_abs"] for v in r["forward"].values())
    ok["grad_vs_reference"] = all(v <= TOL["grad_rel_l2_vs_reference"] for v in r["grad_vs_reference"].values())
    ok["reference_vs_fd"] = all(v is None or v <= TOL["reference_rel_l2_vs_fd"] for v in r["reference_vs_fd"].values())
    ok["drjit_vs_fd"] = all(v is None or v <= TOL["drjit_rel_l2_vs_fd"] for v in r["drjit_vs_fd"].values())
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
            per_seed.append(r)
            if progress:
                progress(f"  {fam:15s} seed {s}: {'pass' if all(r['ok'].values()) else 'FAIL'}")
        agg = {"seeds": list(seeds), "runs": per_seed}
        for part in ("forward", "grad_vs_reference", "reference_vs_fd", "drjit_vs_fd"):
            keys = per_seed[0][part].keys()
            agg[part] = {k: max((r[part][k] for r in per_seed if r[part][k] is not None), default=None) for k in keys}
        agg["fd_used"] = sum(r["fd_used"] for r in per_seed)
        agg["fd_excluded"] = sum(r["fd_excluded"] for r in per_seed)
        agg["pass"] = all(all(r["ok"].values()) for r in per_seed)
        summary["families"][fam] = agg
    summary["pass"] = all(f["pass"] for f in summary["families"].values())
    summary["elapsed_s"] = time.perf_counter() - t0
    return summary


def format_table(summary: dict) -> str:
    T = summary["tolerances"]
    lines = [f"{'family':15s} {'check':18s} {'worst':>10s} {'tol':>8s}  where", "-" * 78]

    def row(fam, check, vals, tol):
        vals = {k: v for k, v in vals.items() if v is not None}
        if not vals:
            lines.append(f"{fam:15s} {check:18s} {'n/a':>10s} {tol:8.0e}")
            return
        k, v = max(vals.items(), key=lambda kv: kv[1])
        lines.append(f"{fam:15s} {check:18s} {v:10.2e} {tol:8.0e}  {k}{'' if v <= tol else '  << FAIL'}")

    for fam, a in summary["families"].items():
        row(fam, "forward max|Δ|", a["forward"], T["forward_max_abs"])
        row(fam, "grad vs reference", a["grad_vs_reference"], T["grad_rel_l2_vs_reference"])
        row(fam, "reference vs FD", a["reference_vs_fd"], T["reference_rel_l2_vs_fd"])
        row(fam, "drjit vs FD", a["drjit_vs_fd"], T["drjit_rel_l2_vs_fd"])
        extras = [r["extra"] for r in a["runs"] if r["extra"]]
        ex = "; ".join(", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in e.items()
                                 if k != "pass") for e in extras[:1])
        lines.append(f"{fam:15s} {'FD coords used':18s} {a['fd_used']:10d} {'':8s}  excluded (non-smooth): "
                     f"{a['fd_excluded']}" + (f"; {ex}" if ex else ""))
        lines.append(f"{fam:15s} {'=> ' + ('PASS' if a['pass'] else 'FAIL')}")
    lines.append(f"overall: {'PASS' if summary['pass'] else 'FAIL'} in {summary['elapsed_s']:.1f} s "
                 f"({summary['variant']})")
    return "\n".join(lines)


def write_json(summary: dict, path) -> None:
    from pathlib import Path
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=1, default=float))
