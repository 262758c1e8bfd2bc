"""Proxy geometry for ray traversal: one Mitsuba mesh with a quad (faces 2k, 2k+1) per surfel k.

The quad of surfel k lies in its plane, centred at p, with half-extents E_u, E_v along t_u, t_v
(E = support_sigmas · max(s, ℓ), see ``lgs_mi.render``). A hit on the quad lies exactly on the surfel plane, so
the BVH returns hits in exact depth order along each ray. The proxies carry no derivatives: the compositor
recomputes every intersection from the parameters.

Embree (llvm) / OptiX (cuda) rebuild the whole BVH on every update (no refit in Mitsuba 3.9), which costs more
than a render at 100k surfels on 2 cores. ``ProxyCache`` therefore keeps the last few proxy scenes and reuses one
whenever the proxy vertices it would build are bit-identical (parameters unchanged), so repeated views of an
unchanged cloud — evaluation, validation, several cameras per step — pay for one build only.
"""
from __future__ import annotations

import time

import drjit as dr
import mitsuba as mi

from .surfel_math import SurfelFrame


def proxy_vertices(S: SurfelFrame) -> mi.Float:
    """Flat (4N·3) vertex positions of the proxy quads, detached."""
    n = dr.width(S.p)
    j = dr.arange(mi.UInt32, 4 * n)
    k = j // 4
    c = j % 4
    su = dr.select((c == 1) | (c == 2), 1.0, -1.0)
    sv = dr.select(c >= 2, 1.0, -1.0)
    g = lambda a: dr.gather(type(a), dr.detach(a), k)
    p, tu, tv, e = g(S.p), g(S.tu), g(S.tv), g(S.extent)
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

    def __init__(self, vertices: mi.Float, n: int):
        t0 = time.perf_counter()
        mesh = mi.Mesh("surfels", 4 * n, 2 * n, has_vertex_normals=False, has_vertex_texcoords=False)
        params = mi.traverse(mesh)
        params["vertex_positions"] = vertices
        params["faces"] = proxy_faces(n)
        params.update()
        self.scene = mi.load_dict({"type": "scene", "surfels": mesh})
        self.vertices = vertices
        self.n = n
        dr.sync_thread()
        self.build_ms = 1e3 * (time.perf_counter() - t0)


class ProxyCache:
    """LRU of proxy scenes, matched by bit-identical proxy vertices."""

    def __init__(self, capacity: int = 4):
        self.capacity = capacity
        self.entries: list[ProxyScene] = []
        self.builds = 0
        self.hits = 0

    def get(self, S: SurfelFrame) -> tuple[ProxyScene, bool]:
        n = dr.width(S.p)
        verts = proxy_vertices(S)
        dr.eval(verts)
        for i, e in enumerate(self.entries):
            if e.n == n and bool(dr.all(e.vertices == verts)):
                self.entries.insert(0, self.entries.pop(i))
                self.hits += 1
                return e, False
        e = ProxyScene(verts, n)
        self.builds += 1
        self.entries.insert(0, e)
        del self.entries[self.capacity:]
        return e, True

    def clear(self) -> None:
        self.entries.clear()


CACHE = ProxyCache()
