"""The ray-traced 2D Gaussian surfel renderer. One public entry point: :func:`render`.

Algorithm (DESIGN §3): every surfel is a proxy polygon in one Mitsuba mesh (``proxies``); pass 1 gathers, without
AD, a K-buffer of surfel ids per ray in depth order (``tracer``); pass 2 recomputes the exact ray–plane
intersection of every recorded hit from the parameters and composites front to back in vectorised form with
Dr.Jit AD (``composite``).

**Low-pass rule** (the ray-traced counterpart of 2DGS's object-space filter). A surfel's response to a ray is
G = exp(−ρ/2) with ρ = min(ρ3D, ρ2D): ρ3D = (ξ/s_u)² + (η/s_v)² at the exact ray–plane hit (ξ, η in-plane
offsets from the centre, metres), and ρ2D = 2‖π(p) − pixel‖², the squared distance in pixels between the ray's
pixel and the projected centre, i.e. a screen-space Gaussian of σ = 1/√2 px (2DGS FilterInvSquare = 2; ρ2D =
‖π(p) − pixel‖²/σ² with σ = ``lowpass_sigma_px`` / ``camera.lowpass_scale``, which also sets the floor ℓ below:
a strided or supersampled camera keeps the low-pass of the camera whose image plane it samples). So a
sub-pixel or steeply tilted surfel still answers with at least a σ = 0.7 px blob around its centre, and its
position gets gradients through ρ2D. The ray must find the surfel: the proxy half-extents are
E = k(o)·max(s, ℓ) with k(o) = sqrt(2 ln(o/α_min)), at most ``support_sigmas`` = sqrt(2 ln 255) = 3.33 (beyond
k(o) σ, o·exp(−ρ/2) < α_min: the hit could not contribute), and 0 for o ≤ α_min; ``support_rule="fixed"`` keeps
3.33 for every opacity (more casts; the image differs only where a low-pass blob reaches past the k(o) support: the
rims of steeply tilted surfels and of sub-pixel ones behind the cloud's centre, see ``docs/speed.md``).
ℓ = ``lowpass_extent`` is a world-space floor (default: σ_lp pixels at the distance from the camera to the cloud's
centre), so a face-on sub-pixel surfel's whole blob is inside its proxy. A hit counts only inside the support
octagon |ξ| ≤ E_u, |η| ≤ E_v, |ξ|/E_u + |η|/E_v ≤ √2, the regular octagon around the ellipse of half-axes E (the
box before 2026-12-24; a cast that meets the box's corners finds nothing there, and an octagon's fan of triangles
traverses faster); the torch reference applies the same rule. The proxy is the octagon itself, or the box around
it where few rays are traced per surfel (``RenderOptions.proxy_shape``): the box has a quarter of the triangles to
build. Either gives the same hits (but for one within ``eval_hits``' 1e-3 support tolerance past the octagon's
slanted edges, which only the box can bring). What stays out of reach: a surfel seen
exactly edge-on has no area and is not hit at all (a rasteriser would still show its 0.7 px blob), and at
grazing angles the blob is cut to the pixels whose ray meets the plane inside the proxy.

Depth is the camera-space z of the ray–plane hit everywhere (upstream 2DGS), so the compositing order, the
expected and median depth and the distortion all use the same per-ray hit.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .. import backend
from ..timing import TIMER
from .camera import Camera
from .options import RenderOptions

__all__ = ["render", "RenderOutput", "RenderOptions", "Camera", "SurfelStatistics", "box_average", "render_scored",
           "SCORED_RAYS_PER_SIDE"]
# every render scored against ground truth casts n × n rays per pixel (``render_scored``)
SCORED_RAYS_PER_SIDE = 2


@dataclass
class RenderOutput:
    """Everything one render call produces. Image tensors are ``mi.TensorXf`` of shape (H, W, C), differentiable.

    rgb (H,W,3) composited colour with background; alpha (H,W,1) = Σ w; depth (H,W,1) expected camera-space
    z = Σ w z / alpha (0 where alpha = 0); median_depth (H,W,1) z of the last hit with T > 0.5; normal (H,W,3)
    Σ w n (world frame, each n flipped to face the camera, not normalised); distortion (H,W,1) 2DGS depth
    distortion; labels (H,W,L) Σ w over the surfels of each layer label (constant layer colours, same pass);
    background the RGB used; stats ray statistics: hits per ray (all rays, and rays that hit), rays that filled
    K while still transmissive (count, fraction of all rays and of hit rays), rays that spent ``max_steps`` casts
    while still transmissive, casts per ray, mean residual transmittance of the rays that hit, proxy build.
    """

    rgb: object
    alpha: object
    depth: object
    median_depth: object
    normal: object
    distortion: object
    labels: object
    background: tuple
    stats: dict
    _probe: object = field(default=None, repr=False)
    _max_weight: object = field(default=None, repr=False)

    @property
    def num_surfels(self) -> int:
        import drjit as dr
        return dr.width(self._max_weight)

    def max_weights(self) -> np.ndarray:
        """Per surfel (length N), the largest blending weight it had in any pixel of this render (forward only)."""
        return np.asarray(self._max_weight.numpy())

    def surfel_stats(self) -> dict:
        """Per-surfel statistics for densification, valid after the backward pass (numpy arrays, length N).

        grad2d: norm of the gradient w.r.t. the surfel's screen-space centre (pixels), this view;
        max_weight: largest blending weight it had in any pixel; visible: it contributed to some pixel.
        """
        import drjit as dr
        g = dr.grad(self._probe)
        gx, gy = np.asarray(g.x.numpy()), np.asarray(g.y.numpy())
        mw = np.asarray(self._max_weight.numpy())
        return {"grad2d": np.sqrt(gx * gx + gy * gy), "max_weight": mw, "visible": mw > 0}

    def numpy(self, name: str) -> np.ndarray:
        return np.asarray(getattr(self, name).numpy())


class SurfelStatistics:
    """Accumulates :meth:`RenderOutput.surfel_stats` over views (what 2DGS/3DGS densification reads).

    ``scale`` multiplies each view's screen-space gradient (densification passes W/2 to work in NDC units)."""

    def __init__(self, n: int):
        self.grad2d_sum = np.zeros(n)
        self.max_weight = np.zeros(n)
        self.views_seen = np.zeros(n, dtype=np.int64)

    def add(self, out: RenderOutput, scale: float = 1.0, rows: int | None = None) -> None:
        """Add one view; ``rows``: only the first rows of the render's surfels (the rest are frozen layers)."""
        s = {k: v[:rows] for k, v in out.surfel_stats().items()}
        self.grad2d_sum += np.where(s["visible"], s["grad2d"] * scale, 0.0)
        self.max_weight = np.maximum(self.max_weight, s["max_weight"])
        self.views_seen += s["visible"]

    def mean_grad2d(self) -> np.ndarray:
        return self.grad2d_sum / np.maximum(self.views_seen, 1)

    def state_dict(self) -> dict:
        return {"grad2d_sum": self.grad2d_sum, "max_weight": self.max_weight, "views_seen": self.views_seen}

    @classmethod
    def from_state(cls, s: dict) -> "SurfelStatistics":
        st = cls(len(s["views_seen"]))
        st.grad2d_sum, st.max_weight, st.views_seen = (np.asarray(s[k]) for k in ("grad2d_sum", "max_weight",
                                                                                  "views_seen"))
        return st


def render_scored(render_view, camera: Camera, n: int | None = None) -> tuple:
    """(rgb clipped to [0, 1], alpha) of ``camera``'s view with n × n rays per pixel (``SCORED_RAYS_PER_SIDE`` by
    default): ``render_view(cam)`` (a ``RenderOutput``) on ``camera.supersampled(n)``, its rays averaged per pixel
    (``box_average``). The low-pass stays the pixel's: ``render`` divides σ by the finer camera's
    ``lowpass_scale``; ``render_view`` passes the floor ℓ of ``camera`` itself, where it sets one. What every score
    against ground truth renders (held-out views, reposed and tried-on layers), as the dataset box-filters its own
    renders."""
    n = SCORED_RAYS_PER_SIDE if n is None else int(n)
    o = render_view(camera.supersampled(n))
    return np.clip(box_average(o.numpy("rgb"), n), 0, 1), box_average(o.numpy("alpha"), n)


def box_average(image: np.ndarray, n: int) -> np.ndarray:
    """An (H·n, W·n, ...) image of a ``Camera.supersampled(n)`` camera taken back to (H, W, ...): the mean of each
    pixel's n × n rays (a box filter over the pixel, as the dataset's renders filter theirs)."""
    n = int(n)
    if n == 1:
        return image
    a = np.asarray(image)
    if a.shape[0] % n or a.shape[1] % n:
        raise ValueError(f"box_average: an image of {a.shape[1]}×{a.shape[0]} is not {n} × n rays per pixel")
    return a.reshape(a.shape[0] // n, n, a.shape[1] // n, n, *a.shape[2:]).mean(axis=(1, 3))


def _check_cloud(cloud, check_finite: bool) -> None:
    import drjit as dr
    n = len(cloud)
    if n == 0:
        raise ValueError("SurfelCloud.means: the cloud is empty (N = 0)")
    shapes = {"means": (n, 3), "quats": (n, 4), "log_scales": (n, 2), "opacity_logits": (n,)}
    for name, shp in shapes.items():
        if tuple(getattr(cloud, name).shape) != shp:
            raise ValueError(f"SurfelCloud.{name}: expected shape {shp}, got {tuple(getattr(cloud, name).shape)}")
    if len(cloud.sh.shape) != 3 or cloud.sh.shape[0] != n or cloud.sh.shape[2] != 3 or cloud.sh.shape[1] not in (1, 4, 9, 16):
        raise ValueError(f"SurfelCloud.sh: expected shape (N, (d+1)^2, 3), got {tuple(cloud.sh.shape)}")
    if dr.width(cloud.layers) != n:
        raise ValueError(f"SurfelCloud.layers: expected {n} labels, got {dr.width(cloud.layers)}")
    if check_finite:
        for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
            if not bool(dr.all(dr.isfinite(dr.detach(getattr(cloud, name).array)))):
                raise ValueError(f"SurfelCloud.{name}: contains NaN/inf")


def _lowpass_floor(cloud, camera: Camera, opts: RenderOptions) -> float:
    if opts.lowpass_extent is not None:
        return float(opts.lowpass_extent)
    m = np.asarray(cloud.means.numpy(), dtype=np.float64)
    centre = 0.5 * (m.min(0) + m.max(0))
    dist = float(np.linalg.norm(centre - camera.center))
    return opts.lowpass_floor(dist, 0.5 * (camera.fx + camera.fy))


def proxies_for(S, floor: float, opts: RenderOptions, rays: int | None = None):
    """(proxy scene, built now) for the surfel frame ``S`` (``surfel_frame`` with low-pass floor ``floor``): exact
    proxies, or with ``opts.proxy_margin`` > 0 margin proxies whose slack is the opaque support (``proxies``), of
    the shape ``opts.shape_for(rays, surfels, fast)`` (``rays``: how many the render traces, None: octagons;
    ``fast``: margin proxies built fast, ``proxies.builds_fast``)."""
    import drjit as dr
    import mitsuba as mi

    from .proxies import CACHE, builds_fast
    from .surfel_math import proxy_extent
    slack = proxy_extent(dr.detach(S.s), dr.opaque(mi.Float, floor), opts) if opts.proxy_margin > 0 else None
    shape = opts.shape_for(rays, dr.width(S.p), builds_fast(opts.proxy_margin))
    return CACHE.get(S, opts.proxy_margin, opts.proxy_max_age, key=(opts.lowpass_extent, opts.support_rule),
                     slack=slack, shape=shape)


def render(clouds, camera: Camera, options: RenderOptions | None = None, pixels=None) -> RenderOutput:
    """Render one or several surfel clouds (layers) from ``camera``.

    clouds: a SurfelCloud or a sequence of them (concatenated; each keeps its ``layers`` labels).
    camera: pinhole ``Camera`` (OpenCV, pixel centres at +0.5).
    options: ``RenderOptions`` (K, background, thresholds, low-pass). Returns a :class:`RenderOutput`.
    pixels: optional mask of the pixels to trace (``mi.Bool`` of H·W, row-major, or a boolean (H, W) array);
        the others cast no ray and read as a miss (background colour, zero alpha, depth, normal, distortion and
        labels). Every traced pixel gets the same bits as in a full render, so a loss that only reads those
        pixels has the same value and gradients. ``stats`` still divide by every pixel of the camera.

    Gradients flow to every parameter tensor that has gradients enabled. After ``dr.backward(loss)``,
    ``out.surfel_stats()`` gives the per-surfel screen-space gradient, max weight and visibility.
    """
    backend.init()
    import drjit as dr
    import mitsuba as mi

    from ..surfels import SurfelCloud
    from .composite import composite
    from .surfel_math import surfel_frame
    from .tracer import record, resort

    opts = options or RenderOptions()
    opts.validate()
    if not isinstance(camera, Camera):
        raise ValueError(f"render: camera must be a lgs_mi.render.Camera, got {type(camera).__name__}")
    if camera.lowpass_scale != 1.0:   # the low-pass of the camera whose image plane this one samples (module doc)
        opts = replace(opts, lowpass_sigma_px=opts.lowpass_sigma_px / camera.lowpass_scale)
    if isinstance(clouds, SurfelCloud):
        clouds = [clouds]
    clouds = list(clouds)
    if not clouds or not all(isinstance(c, SurfelCloud) for c in clouds):
        raise ValueError("render: clouds must be a SurfelCloud or a non-empty sequence of SurfelClouds")
    with TIMER.phase("pose + input checks"):   # the finite check forces the (lazy) posing kernels
        for c in clouds:
            _check_cloud(c, opts.check_finite)
    cloud = SurfelCloud.concat(clouds)
    n = len(cloud)
    num_labels = opts.num_labels or int(dr.max(cloud.layers)[0]) + 1

    if opts.background == "random":
        bg = tuple(float(v) for v in np.random.default_rng(opts.seed).random(3))
    else:
        bg = tuple(float(v) for v in opts.background)
    bg_dr = mi.Color3f(*[dr.opaque(mi.Float, v) for v in bg])  # opaque: no recompilation per background

    probe = dr.zeros(mi.Vector2f, n)
    dr.enable_grad(probe)
    with TIMER.phase("proxies"):
        floor = _lowpass_floor(cloud, camera, opts)
        S = surfel_frame(cloud, camera, floor, opts, probe)
        traced = _pixel_mask(pixels, camera)
        rays = camera.width * camera.height if traced is None else int(dr.count(traced)[0])
        proxy, built = proxies_for(S, floor, opts, rays)

    with TIMER.phase("trace"):
        o, d, pix = camera.rays()
        fwd = tuple(dr.opaque(mi.Float, float(v)) for v in camera.forward)
        kb = record(proxy, S, o, d, pix, fwd, opts, traced)
        resorted = 0
        if proxy.margin > 0 and not built:
            kb, resorted = resort(kb, S, o, d, pix, fwd, opts)
    R = camera.width * camera.height
    has_hits = dr.width(kb.rays) > 0

    H, W = camera.height, camera.width
    with TIMER.phase("composite"):
        if has_hits:
            c = composite(S, kb, o, d, pix, fwd, bg_dr, num_labels, opts)
            inv = dr.zeros(mi.UInt32, R)
            dr.scatter(inv, dr.arange(mi.UInt32, dr.width(kb.rays)), kb.rays)
            hitmask = kb.hits > 0
            # each hit ray has one pixel: the reverse scatter has no conflicts (and the default, Expand, compiles
            # the number of hit rays into the backward kernel, so a fresh process compiled one per render)
            expand = lambda x: dr.gather(type(x), x, inv, hitmask, mode=dr.ReduceMode.NoConflicts)
            rgb = dr.select(hitmask, expand(c["rgb"]), bg_dr)
            fields = {k: expand(c[k]) for k in ("alpha", "depth", "median_depth", "distortion")}
            normal = expand(c["normal"])
            labels = [expand(x) for x in c["labels"]]
            max_w = c["max_weight"]
            T_final = c["T_final"]
        else:
            rgb = dr.zeros(mi.Color3f, R) + bg_dr
            fields = {k: dr.zeros(mi.Float, R) for k in ("alpha", "depth", "median_depth", "distortion")}
            normal = dr.zeros(mi.Vector3f, R)
            labels = [dr.zeros(mi.Float, R) for _ in range(num_labels)]
            max_w = dr.zeros(mi.Float, n)
            T_final = mi.Float(1.0)

        def tensor(x, ch):
            if ch == 1:
                return mi.TensorXf(x, shape=(H, W, 1))
            return mi.TensorXf(dr.ravel(x), shape=(H, W, ch))

        lab = _stack_channels(labels, H, W)
        dr.eval(max_w)
        hits_np = np.asarray(kb.hits.numpy())
        sat = float(dr.count(kb.saturated)[0]) if has_hits else 0.0
        nhit_rays = int((hits_np > 0).sum())
        stats = {
            "rays": R,
            "rays_hit": nhit_rays,
            "hits_per_ray": float(hits_np.mean()),
            "hits_per_hit_ray": float(hits_np[hits_np > 0].mean()) if nhit_rays else 0.0,
            "max_hits": int(hits_np.max(initial=0)),
            "saturated_rays": int(sat),
            "saturated_fraction": sat / R,
            "saturated_fraction_of_hit_rays": sat / max(nhit_rays, 1),
            "out_of_steps_rays": int(dr.count(kb.out_of_steps)[0]),
            "casts_per_ray": kb.casts / R,
            "residual_T_mean": float(dr.mean(T_final)[0]) if has_hits else 1.0,  # over the rays that hit
            "K": int(opts.K),
            "proxy_built": bool(built),
            "proxy_build_ms": proxy.build_ms if built else 0.0,
            "proxy_reused": bool(proxy.margin > 0 and not built),
            "proxy_shape": proxy.shape,
            "resorted_rays": resorted,
            "lowpass_extent": floor,
        }
        return RenderOutput(tensor(rgb, 3), tensor(fields["alpha"], 1), tensor(fields["depth"], 1),
                            tensor(fields["median_depth"], 1), tensor(normal, 3), tensor(fields["distortion"], 1),
                            lab, bg, stats, probe, max_w)


def _pixel_mask(pixels, camera):
    """``render``'s ``pixels`` as an mi.Bool of H·W (None: every pixel)."""
    if pixels is None:
        return None
    import drjit as dr
    import mitsuba as mi
    R = camera.width * camera.height
    if isinstance(pixels, mi.Bool):
        if dr.width(pixels) != R:
            raise ValueError(f"render: pixels has {dr.width(pixels)} entries, the camera {R}")
        return pixels
    a = np.asarray(pixels)
    if a.dtype != bool or a.size != R or a.shape not in ((R,), (camera.height, camera.width)):
        raise ValueError(f"render: pixels must be a boolean ({camera.height}, {camera.width}) array or an "
                         f"mi.Bool of {R}; got {a.dtype} {a.shape}")
    return mi.Bool(np.ascontiguousarray(a.ravel()))


def _stack_channels(chans, H, W):
    import drjit as dr
    import mitsuba as mi
    L = len(chans)
    if L == 1:
        return mi.TensorXf(chans[0], shape=(H, W, 1))
    j = dr.arange(mi.UInt32, H * W * L)
    pixel, chan = j // L, j % L
    flat = dr.zeros(mi.Float, H * W * L)
    for l, ch in enumerate(chans):
        flat = dr.select(chan == l, dr.gather(mi.Float, ch, pixel), flat)
    return mi.TensorXf(flat, shape=(H, W, L))
