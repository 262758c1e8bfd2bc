"""Render options: every knob of the surfel renderer with its default and meaning."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from numbers import Integral, Real
from typing import Optional, Sequence, Union


# ``proxy_shape="auto"``: octagons from this many traced rays per surfel (below it the box's cheaper build wins):
# for proxies built at Embree's high quality (exact proxies, and every proxy on cuda), and for margin proxies built
# fast on llvm, whose octagons take a sixth to a seventh of that to build (lgs_mi.render.proxies; docs/speed.md,
# "Which polygon, built fast")
OCTAGON_RAYS_PER_SURFEL = 2.0
OCTAGON_RAYS_PER_SURFEL_FAST = 0.02


@dataclass
class RenderOptions:
    """Options of :func:`lgs_mi.render.render`.

    K: K-buffer depth, the most contributing surfel hits (α ≥ alpha_min) gathered per ray; rays that fill K
        while still transmissive are counted in ``RenderOutput.stats['saturated_fraction']``.
    max_steps: cap on ray casts per ray (default 4·K): hits that do not contribute cost a cast, not a slot.
    background: RGB in [0,1], or ``"random"`` (one colour per call drawn from ``seed``).
    near: camera-space depth (metres) below which hits are ignored (2DGS: 0.2).
    alpha_max / alpha_min / T_min: α clamp (0.99), skip below 1/255, stop when T·(1−α) < 1e-4 (2DGS).
    lowpass: apply the screen-space low-pass (see ``lgs_mi.render`` docstring).
    lowpass_sigma_px: σ of the screen-space low-pass Gaussian in pixels (2DGS: 1/√2, FilterInvSquare = 2).
    lowpass_extent: world-space floor ℓ (metres) of the proxy half-extents, ``k·max(s, ℓ)``; ``None`` takes
        ``lowpass_sigma_px`` pixels at the distance from the camera to the cloud's bounding-box centre.
    support_sigmas: the largest proxy half-extent in units of σ: sqrt(2 ln 255) ≈ 3.33 (beyond it α < 1/255 for
        o ≤ 1).
    support_rule: ``"opacity"``: k = min(support_sigmas, sqrt(2 ln(o/alpha_min))), the σ at which a surfel of
        opacity o falls below alpha_min (0 when o ≤ alpha_min), so faint surfels get small proxies and cost fewer
        casts; ``"fixed"``: k = support_sigmas for every surfel.
    advance_eps: distance (metres) a ray is moved past each hit; two hits closer than this along a ray count
        as one (float32 resolves ~2.5e-7 m at 3 m).
    dist_near / dist_far: the NDC-like depth mapping of the 2DGS distortion, m = f/(f−n)·(1 − n/z).
    num_labels: channels of the label image (default: max layer label + 1).
    check_finite: reject NaN/inf parameters before tracing (one reduction per parameter).
    proxy_margin / proxy_max_age: training speed-up; with margin m > 0 the proxies are built (1 + m) times larger
        and reused for up to ``proxy_max_age`` renders while the moved surfels stay inside them (``proxies``
        docstring); hits are still evaluated exactly and re-sorted by depth. 0 (default) = exact proxies.
    proxy_shape: the polygon the rays are cast against (``proxies``; the support octagon is the same either way, so
        is every hit but one within the support tolerance past the octagon's slanted edges): ``"octagon"`` (its fan
        of 8 triangles casts about 0.65× as long as the box on the 256² layers), ``"square"`` (the box around it, 2
        triangles: a quarter of the build at high quality, a third built fast), or ``"auto"``: the octagon when the
        render traces at least ``OCTAGON_RAYS_PER_SURFEL`` rays per surfel (proxies built at high quality), or
        ``OCTAGON_RAYS_PER_SURFEL_FAST`` where margin proxies are built fast, the square below that
        (``docs/speed.md``, "Which polygon, built fast").
    seed: seed for ``background="random"``.
    deterministic: the backward pass sums each surfel's gradients in fixed point (``gather``), so gradients are
        the same bits at any thread count; False keeps Dr.Jit's float atomics (order set by the thread schedule).
    """

    K: int = 32
    max_steps: Optional[int] = None
    background: Union[Sequence[float], str] = (0.0, 0.0, 0.0)
    near: float = 0.2
    alpha_max: float = 0.99
    alpha_min: float = 1.0 / 255.0
    T_min: float = 1e-4
    lowpass: bool = True
    lowpass_sigma_px: float = 1.0 / math.sqrt(2.0)
    lowpass_extent: Optional[float] = None
    support_sigmas: float = math.sqrt(2.0 * math.log(255.0))
    support_rule: str = "opacity"
    advance_eps: float = 1e-6
    dist_near: float = 0.2
    dist_far: float = 100.0
    num_labels: Optional[int] = None
    check_finite: bool = True
    seed: int = 0
    proxy_margin: float = 0.0
    proxy_max_age: int = 20
    proxy_shape: str = "auto"
    deterministic: bool = True

    def __post_init__(self):
        # a numpy scalar (a value computed with numpy) would meet Dr.Jit arrays inside the traced loop, where numpy
        # tries to read them and the loop refuses: every real-valued option is held as a Python int or float
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Real) and type(v) not in (bool, int, float):   # np.float64 subclasses float
                setattr(self, f.name, int(v) if isinstance(v, Integral) else float(v))

    def shape_for(self, rays: int | None, surfels: int, fast: bool = False) -> str:
        """The proxy shape of a render that traces ``rays`` rays (None: octagons) through ``surfels`` surfels;
        ``fast``: its proxies are built fast (``proxies.builds_fast``)."""
        if self.proxy_shape != "auto":
            return self.proxy_shape
        per_surfel = OCTAGON_RAYS_PER_SURFEL_FAST if fast else OCTAGON_RAYS_PER_SURFEL
        return "octagon" if rays is None or rays >= per_surfel * surfels else "square"

    @property
    def lowpass_inv_square(self) -> float:
        """1/σ² of the screen-space low-pass, ρ2D = ‖π(p) − pixel‖²/σ² (2DGS FilterInvSquare: 2 by default)."""
        return 1.0 / (self.lowpass_sigma_px * self.lowpass_sigma_px)

    def lowpass_floor(self, distance: float, focal: float) -> float:
        """The low-pass floor ℓ (metres): ``lowpass_sigma_px`` pixels of a camera with focal length ``focal``
        (pixels) at ``distance`` metres (at least ``near``). The one rule for every caller: the renderer's default,
        a training context's fixed extent (the first training camera at the subject's centre), the SDS views'
        (the widest, farthest SDS camera)."""
        return self.lowpass_sigma_px * max(float(distance), self.near) / float(focal)

    def validate(self) -> None:
        if int(self.K) != self.K or self.K < 1:
            raise ValueError(f"RenderOptions.K: must be a positive integer, got {self.K!r}")
        if self.max_steps is not None and (int(self.max_steps) != self.max_steps or self.max_steps < self.K):
            raise ValueError(f"RenderOptions.max_steps: must be None or an integer >= K, got {self.max_steps!r}")
        if not (0 < self.alpha_min < self.alpha_max < 1):
            raise ValueError("RenderOptions.alpha_min/alpha_max: need 0 < alpha_min < alpha_max < 1")
        if not (0 < self.T_min < 1):
            raise ValueError("RenderOptions.T_min: must lie in (0, 1)")
        if self.near < 0 or not math.isfinite(self.near):
            raise ValueError("RenderOptions.near: must be finite and >= 0")
        if self.lowpass_sigma_px <= 0:
            raise ValueError("RenderOptions.lowpass_sigma_px: must be > 0")
        if self.lowpass_extent is not None and not (self.lowpass_extent >= 0 and math.isfinite(self.lowpass_extent)):
            raise ValueError("RenderOptions.lowpass_extent: must be None or a finite value >= 0")
        if self.proxy_shape not in ("auto", "octagon", "square"):
            raise ValueError(f"RenderOptions.proxy_shape: 'auto', 'octagon' or 'square', got {self.proxy_shape!r}")
        if self.support_rule not in ("opacity", "fixed"):
            raise ValueError(f"RenderOptions.support_rule: 'opacity' or 'fixed', got {self.support_rule!r}")
        if self.support_sigmas <= 0:
            raise ValueError("RenderOptions.support_sigmas: must be > 0")
        if self.advance_eps <= 0:
            raise ValueError("RenderOptions.advance_eps: must be > 0")
        if not (0 < self.dist_near < self.dist_far):
            raise ValueError("RenderOptions.dist_near/dist_far: need 0 < dist_near < dist_far")
        if isinstance(self.background, str):
            if self.background != "random":
                raise ValueError(f"RenderOptions.background: a string must be 'random', got {self.background!r}")
        else:
            bg = list(self.background)
            if len(bg) != 3 or not all(math.isfinite(float(v)) for v in bg):
                raise ValueError(f"RenderOptions.background: expected 3 finite values, got {self.background!r}")
        if not (0 <= self.proxy_margin <= 1) or int(self.proxy_max_age) != self.proxy_max_age or self.proxy_max_age < 0:
            raise ValueError("RenderOptions.proxy_margin/proxy_max_age: need 0 <= margin <= 1 and an integer age >= 0")
        if self.num_labels is not None and (int(self.num_labels) != self.num_labels or self.num_labels < 1):
            raise ValueError("RenderOptions.num_labels: must be None or a positive integer")
