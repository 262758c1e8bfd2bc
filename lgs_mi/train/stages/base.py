"""The stage protocol: what the trainer may call on a stage, with no-op defaults, and the helpers stages share.

A stage holds a :class:`~lgs_mi.train.context.SubjectContext` (the subject), its config, a densification strategy
and its frozen layers. It supplies:

- ``init_params(rng)`` → (params, layers): the trainable surfels (canonical space) and their layer labels;
- ``step(it, params, layers, view, bg)`` → (RenderOutput, {name: term}): the loss terms of one iteration; the
  trainer sums them and leaves the ``surrogate_terms`` (SDS: Σ g·x₀ carries a gradient, not a value) out of the
  logged loss;
- hooks with no-op defaults: ``after_backward(it)`` (own optimisers, e.g. camera corrections), ``after_step(it,
  params, layers, optim)`` (scale clipping, distance pruning: row surgery through :func:`select_rows`),
  ``extra_state()`` / ``load_extra_state()`` (checkpointed state beyond the parameters);
- ``evaluate(params, layers, out_dir)`` → held-out metrics (``train.evaluate``);
- ``outputs(params, layers, run_dir)``: the stage's surfel PLYs.

Layer labels: 0 inner (body and inner garments), 1 outer garment, 2 dummy (guidance only, never optimised).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..strategy import DensifyStrategy

INNER, OUTER, DUMMY = 0, 1, 2


class Stage:
    name = "stage"
    surrogate_terms = ("sds",)

    def __init__(self, ctx, cfg):
        self.ctx, self.cfg = ctx, cfg
        self.strategy = DensifyStrategy(cfg.densify, ctx.extent)
        self.sds = None            # the SDS hook, when guidance is on
        self.guidance = "none"     # the prior's description, for the report

    # ---- what the trainer reads ------------------------------------------------------------------------
    @property
    def train(self):
        return self.ctx.train

    @property
    def test(self):
        return self.ctx.test

    @property
    def spatial_lr_scale(self) -> float:
        return self.ctx.spatial_lr_scale

    @property
    def dataset_id(self) -> str:
        return self.ctx.dataset_id

    def init_params(self, rng):
        raise NotImplementedError

    def step(self, it, params, layers, view, bg):
        raise NotImplementedError

    def evaluate(self, params, layers, out_dir=None) -> dict:
        raise NotImplementedError

    def after_backward(self, it: int) -> None:
        """Called after ``dr.backward``, before the Adam step."""

    def after_step(self, it: int, params: dict, layers: np.ndarray, optim) -> tuple:
        """Called after the Adam step: (params, layers, info)."""
        return params, layers, {}

    def extra_state(self) -> dict:
        return {"sds": self.sds.state_dict()} if self.sds is not None else {}

    def load_extra_state(self, state: dict) -> None:
        if self.sds is not None and "sds" in state:
            self.sds.load_state_dict(state["sds"])

    def outputs(self, params, layers, run) -> None:
        """Write the stage's surfel PLYs into the run folder."""

    def extra_metrics(self) -> dict:
        """Stage-specific entries of metrics.json."""
        return {}

    def report(self, rep, final: dict, run, metrics: dict) -> None:
        """Stage-specific sections of report.html (after the shared summary and loss curve)."""

    # ---- shared pieces ---------------------------------------------------------------------------------
    def cloud(self, params, layers):
        """The trainable surfels as a SurfelCloud (canonical space)."""
        import mitsuba as mi

        from ...surfels import SurfelCloud
        return SurfelCloud(params["means"], params["quats"], params["log_scales"], params["opacity_logits"],
                           params["sh"], mi.UInt32(np.asarray(layers).astype(np.uint32)))

    def composite(self, params, layers) -> list:
        """The canonical clouds a view of this stage shows, as its evaluation renders them: the trained surfels,
        and the frozen layer beside them where there is one."""
        return [self.cloud(params, layers)]

    def attach_guidance(self, prior, prompt_stage: str, prompt: str = "") -> None:
        """The SDS term with ``prior`` (settings from ``cfg.guidance``); ``prompt`` replaces the stage's default
        prompt unless the config names one."""
        import dataclasses

        from ...guidance.hook import SDSHook
        g = self.cfg.guidance.validate()
        if prompt and not g.prompt:
            g = dataclasses.replace(g, prompt=prompt)
        self.sds = SDSHook(g, prior, self.ctx.can, self.ctx.sds_body, stage=prompt_stage, seed=self.cfg.seed)
        self.guidance = prior.describe()

    def sds_terms(self, it, render) -> dict:
        """{'sds': term} on active iterations; ``render(camera, bg, pose)`` renders what SDS sees."""
        return self.sds(it, render) if self.sds is not None else {}

    @staticmethod
    def stats_small(out) -> dict:
        return {"hits": out.stats["hits_per_hit_ray"], "saturated": out.stats["saturated_fraction_of_hit_rays"],
                "residual_T": out.stats["residual_T_mean"], "proxy_ms": out.stats["proxy_build_ms"]}


def sample_on_mesh(vertices, faces, n: int, rng, init_sigma: float, opacity: float, sh_degree: int = 0,
                   rgb=None) -> dict:
    """``n`` surfels by area on a mesh, along the face normals, σ = init_sigma·sqrt(area / n), one opacity;
    grey (SH 0) unless ``rgb`` (N,3 linear). Returns numpy-backed Dr.Jit parameter tensors."""
    import mitsuba as mi
    import trimesh

    from ...geometry import quats_from_normals
    from ...surfels import SH_C0, opacity_logit
    m = trimesh.Trimesh(vertices, faces, process=False)
    pts, fid = trimesh.sample.sample_surface(m, int(n), seed=int(rng.integers(1 << 31)))
    nrm = m.face_normals[fid]
    sigma = init_sigma * np.sqrt(m.area / n)
    logit = opacity_logit(opacity)
    f32 = lambda a: mi.TensorXf(np.ascontiguousarray(a, np.float32))
    sh = np.zeros((n, (sh_degree + 1) ** 2, 3))
    if rgb is not None:
        sh[:, 0, :] = (np.asarray(rgb) - 0.5) / SH_C0
    return {"means": f32(pts), "quats": f32(quats_from_normals(nrm, rng)),
            "log_scales": f32(np.full((n, 2), np.log(sigma))), "opacity_logits": f32(np.full(n, logit)),
            "sh": f32(sh)}


def seen_labels(ctx, cloud, views, min_weight: float = 0.1) -> tuple:
    """Per surfel of a canonical cloud and per view (exact renders, observed pose): whether it reaches blending
    weight ``min_weight``, and then the label mask at its projected centre (-1 when it does not, or lies behind
    the camera). Returns (views seen in (N,), labels (V, N)); ``seen_as`` reads them for any label set."""
    import drjit as dr

    x = ctx.poser.pose_numpy(np.asarray(cloud.means.numpy(), np.float64))
    seen, labs = np.zeros(len(cloud)), []
    with dr.suspend_grad():
        for v in views:
            vis = ctx.render(cloud, v.camera, (1.0, 1.0, 1.0), exact=True).max_weights() >= min_weight
            uv, z = v.camera.project(x)
            px = np.clip(np.floor(np.nan_to_num(uv)).astype(int), 0, [v.camera.width - 1, v.camera.height - 1])
            seen += vis
            labs.append(np.where(vis & (z > 0), v.labels[px[:, 1], px[:, 0]], -1))
    return seen, np.array(labs).reshape(len(labs), len(cloud))


def seen_as(seen, labels_per_view, labels) -> np.ndarray:
    """The surfels the training images coloured as one of ``labels`` (from ``seen_labels``): in at least half of
    the views where they are seen, the label at their projected centre is in ``labels``."""
    agree = np.isin(labels_per_view, labels).sum(0)
    return (seen > 0) & (agree >= 0.5 * seen)


def surfels_seen_as(ctx, cloud, views, labels, min_weight: float = 0.1) -> np.ndarray:
    """``seen_as`` of one label set, from its own ``seen_labels`` pass."""
    return seen_as(*seen_labels(ctx, cloud, views, min_weight), labels)


INNER_LABELS = (1, 3)   # dataset labels of the inner layer: body (skin) and inner garment


def at_opacity(cloud, opacity: float):
    """``cloud`` with every surfel at ``opacity``: whether a surfel is seen is then a matter of where it is, not of
    its learnt (or just reset) opacity."""
    import dataclasses

    import mitsuba as mi

    from ...surfels import opacity_logit
    return dataclasses.replace(cloud, opacity_logits=mi.TensorXf(
        np.full(len(cloud), float(opacity_logit(opacity)), np.float32)))


def seen_where_they_are(ctx, cloud, opacity: float, labels) -> np.ndarray:
    """Which surfels of ``cloud`` the training views (every ``SEEN_EVERY``-th) see as one of ``labels``, all of them
    at ``opacity`` (``at_opacity``): stage 2's unseen inner surfels, stage 4's held ones."""
    return surfels_seen_as(ctx, at_opacity(cloud, opacity), ctx.train[::SEEN_EVERY], labels)


SKIN_LABEL = 1          # dataset label of bare skin ("body")
CONTINUE_M = 0.03       # init_colour='skin': a seen inner surface continues this far under the garment


@dataclass
class ColourSource:
    """An earlier stage's layer (canonical space) with what the training images said of its surfels
    (``seen_labels`` over one of every ``every``-th training view): one render pass, read by every later
    ``nearest_colours`` call of a stage (its initial colours and, in stage 2, the recolouring after the last step)."""
    means: np.ndarray       # (N, 3)
    sh: np.ndarray          # (N, C, 3)
    votes: tuple            # seen_labels(...)


SEEN_EVERY = 3          # the seen / colour votes read one of every third training view


def read_colour_source(ctx, source_ply, every: int = SEEN_EVERY):
    """The ``ColourSource`` of a surfel PLY, or None when the file is missing."""
    from pathlib import Path
    if not Path(source_ply).is_file():
        return None
    from ...surfels import SurfelCloud
    src = SurfelCloud.load_ply(source_ply)
    return ColourSource(np.asarray(src.means.numpy(), np.float64), np.asarray(src.sh.numpy()),
                        seen_labels(ctx, src, ctx.train[::every]))      # one render pass for every label set


def nearest_colours(params: dict, source, labels, mode: str, k: int = 8, normal_of=None) -> dict:
    """Colours from an earlier stage's layer (a ``ColourSource``), from its surfels that the training images
    coloured as one of ``labels`` (``seen_as``):

    - ``'nearest'``: each surfel takes the SH of the nearest such surfel, so surfels no camera saw start from the
      colour of the closest surface of their layer that one did;
    - ``'skin'``: the per-channel median SH of the ``k`` nearest such surfels where the nearest lies within
      ``CONTINUE_M`` (the seen surface — trousers at a shirt's hem — continues a little under the garment), else
      the subject's skin tone, the per-channel median SH of all the surfels seen as skin (label 1): farther under a
      garment the inner layer is taken to be skin until SDS says otherwise. The medians keep a few mislabelled
      source surfels from making patches; one tone rather than the nearest skin's keeps the shading of the arms
      and neck (and their mislabelled edges) off the torso (docs/decomposition.md: +2.4 dB hidden PSNR). With
      ``normal_of`` (canonical points (N, 3) -> their posed unit normals) the tone's colour (SH DC) is the seen
      skin's at the surfel's own normal instead (``skin_shading.SkinShading``): shaded as the skin facing that way.
    - ``'grey'`` or no source (None): unchanged."""
    if mode == "grey" or source is None:
        return params
    import mitsuba as mi
    from scipy.spatial import cKDTree

    ok = seen_as(*source.votes, labels)
    if not ok.any():
        return params
    means, sh_src = source.means, source.sh
    x = np.asarray(params["means"].numpy(), np.float64)
    sh = np.asarray(params["sh"].numpy()).copy()
    c = min(sh.shape[1], sh_src.shape[1])
    if mode == "nearest":
        _, idx = cKDTree(means[ok]).query(x)
        sh[:, :c] = sh_src[ok][idx, :c]
    else:
        skin = seen_as(*source.votes, (SKIN_LABEL,))
        skin_dc = None
        if normal_of is not None:
            from .skin_shading import SkinShading
            fit = SkinShading.fit(normal_of(means[skin]), sh_src[skin, 0])
            skin_dc = None if fit is None else (lambda p: fit(normal_of(p)))
        sh[:, :c] = continued_colours(x, means[ok], sh_src[ok, :c], sh_src[skin, :c], k, skin_dc=skin_dc)
    out = dict(params)
    out["sh"] = mi.TensorXf(np.ascontiguousarray(sh, np.float32))
    return out


def continued_colours(x, seen_means, seen_sh, skin_sh, k: int = 8, continue_m: float = CONTINUE_M, skin_dc=None):
    """``init_colour='skin'`` (``nearest_colours``) on arrays: per point of ``x``, the per-channel median of the
    ``k`` nearest seen surfels' SH where the nearest is within ``continue_m``, else the per-channel median of
    all the skin surfels' SH (of the nearest seen ones when none was seen as skin), its DC ``skin_dc(points)``
    when given (the shaded tone: a ``SkinShading`` at the points' posed normals)."""
    from scipy.spatial import cKDTree
    x = np.asarray(x, np.float64)
    kk = min(k, len(seen_means))
    d, idx = cKDTree(seen_means).query(x, k=kk)
    d, idx = d.reshape(len(x), kk), idx.reshape(len(x), kk)
    out = np.median(seen_sh[idx], axis=1)
    far = d[:, 0] > continue_m
    if len(skin_sh) and far.any():
        out[far] = np.median(skin_sh, axis=0)
        if skin_dc is not None:
            out[far, 0] = skin_dc(x[far])
    return out


def dummy_cloud(vertices, faces, n: int, rng, init_sigma: float, sh_degree: int = 0):
    """Frozen guidance surfels (recipe: opaque, on the surface, random colours, never optimised), layer DUMMY."""
    import mitsuba as mi

    from ...surfels import SurfelCloud
    p = sample_on_mesh(vertices, faces, n, rng, init_sigma, 0.99, sh_degree, rgb=rng.random((n, 3)))
    return SurfelCloud(p["means"], p["quats"], p["log_scales"], p["opacity_logits"], p["sh"],
                       mi.UInt32(np.full(n, DUMMY, np.uint32)))


def detach_rows(x, keep):
    """``x`` (N, ...) with the rows where ``keep`` (1 or 0; (N,) for x (N,), else (N, 1, ...)) is 0 detached: same
    values, their gradient stopped (stage 2's unseen colours, stage 4's held surfels)."""
    import drjit as dr
    return x * keep + dr.detach(x) * (1.0 - keep)


def clip_scales(params: dict, max_scale: float) -> dict:
    """log s ← min(log s, log max_scale) per axis (recipe: after every optimiser step); 0 = no clip."""
    if not max_scale or max_scale <= 0:
        return params
    return clip_log_scales(params, float(np.log(max_scale)))


def clip_log_scales(params: dict, log_cap) -> dict:
    """log s ← min(log s, ``log_cap``) per axis; ``log_cap`` one float, or an (N, 1) mi.TensorXf per surfel
    (stage 4: each layer at its own stage's clip, inf where none)."""
    import drjit as dr
    import mitsuba as mi
    clipped = mi.TensorXf(dr.minimum(dr.detach(params["log_scales"]), log_cap))
    dr.enable_grad(clipped)
    return {**params, "log_scales": clipped}


def select_rows(params: dict, layers: np.ndarray, keep: np.ndarray, optim, strategy) -> tuple:
    """Keep the surfels ``keep`` (bool mask): parameters, labels, Adam moments and densification statistics."""
    import drjit as dr
    import mitsuba as mi
    idx = np.nonzero(keep)[0]
    out = {}
    for k, v in params.items():
        a = np.asarray(v.numpy())[idx]
        out[k] = mi.TensorXf(np.ascontiguousarray(a, np.float32))
        dr.enable_grad(out[k])
    optim.select_rows(idx)
    strategy.reset_stats(len(idx))
    return out, np.asarray(layers)[idx], {"pruned_far": int((~keep).sum()), "surfels": int(len(idx))}

