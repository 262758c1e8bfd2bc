"""Proxy geometry for ray traversal: one Mitsuba mesh with a polygon per surfel (``SHAPES``).

The proxy of surfel k lies in its plane, centred at p, scaled by the half-extents E_u, E_v along t_u, t_v
(E = k(o)·max(s, ℓ), see ``lgs_mi.render``): the support octagon itself (a fan of 8 triangles from the centre,
faces 8k…8k+7) or the square around it (faces 2k, 2k+1). A hit on a proxy lies exactly on the surfel plane, so
the BVH returns hits in exact depth order along each ray. The proxies carry no derivatives: the compositor
recomputes every intersection from the parameters, and counts it only inside the octagon, so the two shapes give
the same hits (but for a hit within ``eval_hits``' 1e-3 support tolerance past the octagon's slanted edges, which
only the square can bring). On the 256² layers the octagons cast 0.65× as long as the squares (0.85× the casts: a
cast that meets the square outside the ellipse, 21.5 % of its area, finds α below α_min there, and the octagon
leaves 5.2 %; Mitsuba builds Embree's BVH at high quality, and the fan's small triangles bound the surfel more
tightly than two half-squares), but take 3.7× as long to build.

Embree (llvm) / OptiX (cuda) rebuild the whole BVH on every update (no refit in Mitsuba 3.9), which costs more
than a render at 100k surfels on 2 cores. ``ProxyCache`` therefore keeps the last few proxy scenes and reuses one
whenever the proxy vertices it would build are bit-identical (parameters unchanged), so repeated views of an
unchanged cloud — evaluation, validation, several cameras per step — pay for one build only. Mitsuba builds a
scene's BVH at Embree's high quality (spatial splits). Margin proxies, which training replaces every few renders,
are built on llvm as a shape group (whose Embree scene gets the default, medium quality) under one identity
instance instead: 5.5–7× faster to build (14,000 octagons of the 256² layers: 36 against 215 ms), casts 0.98–1.08×
as long (docs/speed.md, "Margin proxies built fast"). Exact proxies, which evaluation and validation reuse over
many views, keep the high quality.

**Margin reuse** (training; ``RenderOptions.proxy_margin`` m > 0, DESIGN cost model). Proxies are then built with
half-extents E + m·E₁ (E₁ the support of an opaque surfel, so the slack does not vanish with the opacity) and
reused while the cloud moves, as long as (i) the surfel count is unchanged, (ii) the entry is younger than
``proxy_max_age`` renders and (iii) every vertex c of every surfel's *current* support octagon stays inside its
stale proxy's slab: with a = |⟨c − p₀, t_u0⟩| + 2|⟨c − p₀, n₀⟩| and b the same along t_v, a ≤ E'_u and b ≤ E'_v
(E' = E₀ + m·E₁ the stale half-extents), and for an octagon also a/E'_u + b/E'_v ≤ √2. The factor 2 keeps
the current support reachable for rays up to 63° from the stale normal; beyond that a surfel near its support edge
can be missed until the next rebuild (its α there is small). The proxies only nominate candidates: every hit is
evaluated exactly from the current parameters, and the recorded hits are re-sorted by their exact depth per ray
(``tracer.resort``) because stale planes may order two nearby surfels differently. Exact rendering (margin 0)
never reuses a moved cloud.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from .surfel_math import SurfelFrame, in_support


_TAN8 = 0.41421356237309503    # tan(π/8)


@dataclass(frozen=True)
class ProxyShape:
    """One surfel's proxy polygon: vertices in units of (E_u, E_v) along (t_u, t_v) and a triangle list over them,
    a power of two of triangles, so that a hit's surfel is its face index >> ``shift``."""
    vertices: tuple
    faces: tuple

    def __post_init__(self):
        if len(self.faces) & (len(self.faces) - 1):
            raise ValueError(f"ProxyShape: {len(self.faces)} faces, not a power of two")

    @property
    def shift(self) -> int:
        return len(self.faces).bit_length() - 1


# the square around the support (its corners, 17.2 % of its area, lie outside the octagon) and the octagon
# that is the support: its centre, then (±1, ±tan π/8), (±tan π/8, ±1), a fan of 8 triangles from the centre
SHAPES = {
    "square": ProxyShape(((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)), ((0, 1, 2), (0, 2, 3))),
    "octagon": ProxyShape(((0.0, 0.0), (1.0, -_TAN8), (1.0, _TAN8), (_TAN8, 1.0), (-_TAN8, 1.0), (-1.0, _TAN8),
                           (-1.0, -_TAN8), (-_TAN8, -1.0), (_TAN8, -1.0)),
                          tuple((0, 1 + i, 1 + (i + 1) % 8) for i in range(8))),
}


def proxy_vertices(S: SurfelFrame, extent: mi.Vector2f | None = None, shape: str = "octagon") -> mi.Float:
    """Flat vertex positions of the proxy polygons (half-extents ``extent``, default E), detached."""
    sh = SHAPES[shape]
    m = len(sh.vertices)
    n = dr.width(S.p)
    j = dr.arange(mi.UInt32, m * n)
    k = j // m
    c = j % m
    su = dr.gather(mi.Float, mi.Float([a for a, _ in sh.vertices]), c)
    sv = dr.gather(mi.Float, mi.Float([b for _, b in sh.vertices]), c)
    g = lambda a: dr.gather(type(a), dr.detach(a), k)
    p, tu, tv, e = g(S.p), g(S.tu), g(S.tv), g(S.extent if extent is None else extent)
    v = p + tu * (su * e.x) + tv * (sv * e.y)
    return dr.ravel(v)


def proxy_faces(n: int, shape: str = "octagon") -> mi.UInt32:
    sh = SHAPES[shape]
    m, f = len(sh.vertices), len(sh.faces)
    j = dr.arange(mi.UInt32, f * n)
    k = j // f
    i = j % f
    base = m * k
    corner = lambda c: base + dr.gather(mi.UInt32, mi.UInt32([t[c] for t in sh.faces]), i)
    return dr.ravel(mi.Vector3u(corner(0), corner(1), corner(2)))


def builds_fast(margin: float) -> bool:
    """Whether proxies of ``margin`` are built fast (module docstring): margin proxies on llvm."""
    return margin > 0 and mi.variant().startswith("llvm")


class ProxyScene:
    """A Mitsuba scene holding the proxy mesh of one set of surfels."""

    @property
    def shift(self) -> int:
        """A hit's surfel is its face index >> shift."""
        return SHAPES[self.shape].shift

    @property
    def fast(self) -> bool:
        """Whether this scene was built fast (``builds_fast``: a shape group under one instance)."""
        return builds_fast(self.margin)

    def __init__(self, vertices: mi.Float, n: int, frame: SurfelFrame | None = None, margin: float = 0.0,
                 extent: mi.Vector2f | None = None, shape: str = "octagon"):
        """``frame`` and ``extent`` (margin entries only): the surfels and the half-extents the proxies were built
        with; ``shape``: the name of the polygon in ``SHAPES`` that ``vertices`` hold."""
        t0 = time.perf_counter()
        sh = SHAPES[shape]
        mesh = mi.Mesh("surfels", len(sh.vertices) * n, len(sh.faces) * n, has_vertex_normals=False,
                       has_vertex_texcoords=False)
        params = mi.traverse(mesh)
        params["vertex_positions"] = vertices
        params["faces"] = proxy_faces(n, shape)
        params.update()
        if builds_fast(margin):
            # Embree builds a shape group's BVH at its default (medium) quality, without the spatial splits of
            # the high quality Mitsuba gives a scene: the group and its one identity instance (module docstring)
            group = mi.load_dict({"type": "shapegroup", "surfels": mesh})
            self.scene = mi.load_dict({"type": "scene", "group": group,
                                       "instance": mi.load_dict({"type": "instance", "group": group})})
        else:
            self.scene = mi.load_dict({"type": "scene", "surfels": mesh})
        self.vertices = vertices
        self.n = n
        self.shape = shape
        self.margin = margin
        self.key = None
        self.age = 0
        # the frame the proxies were built from (margin entries only): p, t_u, t_v, n and their half-extents
        self.frame = None if frame is None else (frame.p, frame.tu, frame.tv, frame.n, extent)
        dr.sync_thread()
        self.build_ms = 1e3 * (time.perf_counter() - t0)


class ProxyCache:
    """LRU of proxy scenes, matched by bit-identical proxy vertices."""

    def __init__(self, capacity: int = 4):
        self.capacity = capacity
        self.entries: list[ProxyScene] = []
        self.builds = 0
        self.hits = 0
        self.reuses = 0

    def get(self, S: SurfelFrame, margin: float = 0.0, max_age: int = 0, key=None, slack: mi.Vector2f | None = None,
            shape: str = "octagon") -> tuple[ProxyScene, bool]:
        """(proxy scene, built now). Exact match first; with ``margin`` > 0 a moved cloud may reuse the newest
        margin entry with the same ``key`` and ``shape`` that still contains it (module docstring). The renderer
        passes its low-pass extent as the key: proxies sized for a coarser camera contain the current ones too, but
        would cost far more casts per ray (and run rays out of steps). Margin proxies have half-extents E +
        m·``slack`` (required with a margin): the renderer passes the opacity-free support, so a faint surfel's
        proxy keeps room to move and to grow as its opacity rises."""
        n = dr.width(S.p)
        # a margin request never takes an exact entry (nor the reverse): which proxies a render used is then a
        # function of the margin builds alone, so a resumed run (empty cache after a checkpoint) repeats the
        # uninterrupted one
        if margin == 0:
            verts = proxy_vertices(S, shape=shape)
            dr.eval(verts)
            for i, e in enumerate(self.entries):
                if e.n == n and e.margin == 0 and e.shape == shape and bool(dr.all(e.vertices == verts)):
                    self.entries.insert(0, self.entries.pop(i))
                    self.hits += 1
                    return e, False
            e = ProxyScene(verts, n, shape=shape)
        else:
            support = None
            for i, e in enumerate(self.entries):
                if e.margin == margin and e.key == key and e.n == n and e.shape == shape and e.age < max_age:
                    if support is None:
                        support = proxy_vertices(S, shape="octagon")
                        dr.eval(support)
                    if contains(e, support, n):
                        e.age += 1
                        self.entries.insert(0, self.entries.pop(i))
                        self.reuses += 1
                        return e, False
            if slack is None:
                raise ValueError("ProxyCache.get: a margin request needs its slack (lgs_mi.render.proxies_for)")
            ext = S.extent + margin * slack
            e = ProxyScene(proxy_vertices(S, ext, shape), n, S.detached(), margin, ext, shape)
            e.key = key
        self.builds += 1
        # margin entries share the LRU with exact ones: a stage that renders several poses (SDS renders the
        # canonical and the SDS pose) keeps one live entry per pose
        self.entries.insert(0, e)
        del self.entries[self.capacity:]
        return e, True

    def clear(self) -> None:
        self.entries.clear()


def contains(entry: ProxyScene, support: mi.Float, n: int) -> bool:
    """Every vertex of the current support octagons (flat ``support``, ``proxy_vertices(..., shape="octagon")``)
    lies in the slab of its surfel's stale margin proxy in ``entry`` (a square, or an octagon)."""
    p0, tu0, tv0, n0, e0 = entry.frame
    m = len(SHAPES["octagon"].vertices)
    k = dr.arange(mi.UInt32, m * n) // m
    g = lambda a: dr.gather(type(a), a, k)
    c = dr.unravel(mi.Point3f, support)
    r = c - g(p0)
    off = 2.0 * dr.abs(dr.dot(r, g(n0)))
    e = g(e0)
    ok = in_support(dr.abs(dr.dot(r, g(tu0))) + off, dr.abs(dr.dot(r, g(tv0))) + off, e.x, e.y,
                    octagon=entry.shape == "octagon")
    return bool(dr.all(ok))


CACHE = ProxyCache()
