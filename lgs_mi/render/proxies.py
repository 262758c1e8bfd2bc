"""Proxy geometry for ray traversal: one Mitsuba mesh with a quad (faces 2k, 2k+1) per surfel k.

The quad of surfel k lies in its plane, centred at p, with half-extents E_u, E_v along t_u, t_v
(E = k(o)·max(s, ℓ), see ``lgs_mi.render``). A hit on the quad lies exactly on the surfel plane, so
the BVH returns hits in exact depth order along each ray. The proxies carry no derivatives: the compositor
recomputes every intersection from the parameters.

Embree (llvm) / OptiX (cuda) rebuild the whole BVH on every update (no refit in Mitsuba 3.9), which costs more
than a render at 100k surfels on 2 cores. ``ProxyCache`` therefore keeps the last few proxy scenes and reuses one
whenever the proxy vertices it would build are bit-identical (parameters unchanged), so repeated views of an
unchanged cloud — evaluation, validation, several cameras per step — pay for one build only.

**Margin reuse** (training; ``RenderOptions.proxy_margin`` m > 0, DESIGN cost model). Proxies are then built with
half-extents E + m·E₁ (E₁ the support of an opaque surfel, so the slack does not vanish with the opacity) and
reused while the cloud moves, as long as (i) the surfel count is unchanged, (ii) the entry is younger than
``proxy_max_age`` renders and (iii) every corner c of every surfel's *current* quad stays inside its stale quad's
slab: |⟨c − p₀, t_u0⟩| + 2|⟨c − p₀, n₀⟩| ≤ E_u0 + m·E₁u0 (same for v). The factor 2 keeps
the current support reachable for rays up to 63° from the stale normal; beyond that a surfel near its support edge
can be missed until the next rebuild (its α there is small). The proxies only nominate candidates: every hit is
evaluated exactly from the current parameters, and the recorded hits are re-sorted by their exact depth per ray
(``tracer.resort``) because stale planes may order two nearby surfels differently. Exact rendering (margin 0)
never reuses a moved cloud.
"""
from __future__ import annotations

import time

import drjit as dr
import mitsuba as mi

from .surfel_math import SurfelFrame


def proxy_vertices(S: SurfelFrame, extent: mi.Vector2f | None = None) -> mi.Float:
    """Flat (4N·3) vertex positions of the proxy quads (half-extents ``extent``, default E), detached."""
    n = dr.width(S.p)
    j = dr.arange(mi.UInt32, 4 * n)
    k = j // 4
    c = j % 4
    su = dr.select((c == 1) | (c == 2), 1.0, -1.0)
    sv = dr.select(c >= 2, 1.0, -1.0)
    g = lambda a: dr.gather(type(a), dr.detach(a), k)
    p, tu, tv, e = g(S.p), g(S.tu), g(S.tv), g(S.extent if extent is None else extent)
    v = p + tu * (su * e.x) + tv * (sv * e.y)
    return dr.ravel(v)


def proxy_faces(n: int) -> mi.UInt32:
    j = dr.arange(mi.UInt32, 2 * n)
    k = j // 2
    second = (j % 2) == 1
    base = 4 * k
    f = mi.Vector3u(base, base + dr.select(second, 2, 1), base + dr.select(second, 3, 2))
    return dr.ravel(f)


class ProxyScene:
    """A Mitsuba scene holding the proxy mesh of one set of surfels."""

    def __init__(self, vertices: mi.Float, n: int, frame: SurfelFrame | None = None, margin: float = 0.0,
                 extent: mi.Vector2f | None = None):
        """``frame`` and ``extent`` (margin entries only): the surfels and the half-extents the quads were built with."""
        t0 = time.perf_counter()
        mesh = mi.Mesh("surfels", 4 * n, 2 * n, has_vertex_normals=False, has_vertex_texcoords=False)
        params = mi.traverse(mesh)
        params["vertex_positions"] = vertices
        params["faces"] = proxy_faces(n)
        params.update()
        self.scene = mi.load_dict({"type": "scene", "surfels": mesh})
        self.vertices = vertices
        self.n = n
        self.margin = margin
        self.key = None
        self.age = 0
        # the frame the quads were built from (margin entries only): p, t_u, t_v, n and their half-extents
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

    def get(self, S: SurfelFrame, margin: float = 0.0, max_age: int = 0, key=None, slack: mi.Vector2f | None = None
            ) -> tuple[ProxyScene, bool]:
        """(proxy scene, built now). Exact match first; with ``margin`` > 0 a moved cloud may reuse the newest
        margin entry with the same ``key`` that still contains it (module docstring). The renderer passes its
        low-pass extent as the key: proxies sized for a coarser camera contain the current ones too, but would
        cost far more casts per ray (and run rays out of steps). Margin quads have half-extents E + m·``slack``
        (required with a margin): the renderer passes the opacity-free support, so a faint surfel's quad keeps room
        to move and to grow as its opacity rises."""
        n = dr.width(S.p)
        verts = proxy_vertices(S)
        dr.eval(verts)
        # a margin request never takes an exact entry (nor the reverse): which proxies a render used is then a
        # function of the margin builds alone, so a resumed run (empty cache after a checkpoint) repeats the
        # uninterrupted one
        for i, e in enumerate(self.entries if margin == 0 else ()):
            if e.n == n and e.margin == 0 and bool(dr.all(e.vertices == verts)):
                self.entries.insert(0, self.entries.pop(i))
                self.hits += 1
                return e, False
        if margin > 0:
            for i, e in enumerate(self.entries):
                if (e.margin == margin and e.key == key and e.n == n and e.age < max_age
                        and contains(e.frame, verts, n)):
                    e.age += 1
                    self.entries.insert(0, self.entries.pop(i))
                    self.reuses += 1
                    return e, False
            if slack is None:
                raise ValueError("ProxyCache.get: a margin request needs its slack (lgs_mi.render.proxies_for)")
            ext = S.extent + margin * slack
            e = ProxyScene(proxy_vertices(S, ext), n, S.detached(), margin, ext)
            e.key = key
            self.builds += 1
            # margin entries share the LRU with exact ones: a stage that renders several poses (SDS renders the
            # canonical and the SDS pose) keeps one live entry per pose
            self.entries.insert(0, e)
            del self.entries[self.capacity:]
            return e, True
        e = ProxyScene(verts, n)
        self.builds += 1
        self.entries.insert(0, e)
        del self.entries[self.capacity:]
        return e, True

    def clear(self) -> None:
        self.entries.clear()


def contains(frame, verts: mi.Float, n: int) -> bool:
    """Every corner of the current quads (flat ``verts``) lies in the slab of its stale margin quad."""
    p0, tu0, tv0, n0, e0 = frame
    k = dr.arange(mi.UInt32, 4 * n) // 4
    g = lambda a: dr.gather(type(a), a, k)
    c = dr.unravel(mi.Point3f, verts)
    r = c - g(p0)
    off = 2.0 * dr.abs(dr.dot(r, g(n0)))
    e = g(e0)
    ok = (dr.abs(dr.dot(r, g(tu0))) + off <= e.x) & (dr.abs(dr.dot(r, g(tv0))) + off <= e.y)
    return bool(dr.all(ok))


CACHE = ProxyCache()
