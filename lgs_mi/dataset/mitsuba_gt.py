"""Ground-truth views of meshes rendered with Mitsuba 3 (ray traced, deterministic, noise-free).

Each ``TexturedMesh`` becomes a Mitsuba mesh with a diffuse BSDF whose reflectance is its texture (bitmap) or its
vertex colours (``mesh_attribute``). Per camera and pixel:

- **rgb** — s×s stratified samples per pixel (box filter). At each hit the albedo is read from the Mitsuba BSDF
  (``eval_diffuse_reflectance``); ``shading="lit"`` multiplies it by a fixed world-space lighting — ambient plus
  two directional lights with ray-traced shadows, Lambertian, no view dependence — and ``shading="albedo"``
  leaves it unlit. Both are exact per sample, so images are noise-free and identical for a given input.
- **carried lighting** (``lit_as``, another GTScene of the same meshes in another pose): each sample is lit where
  its point — the same triangle, the same barycentrics — lies in that scene, with that scene's normal and shadows.
  This is the light a texture baked in that pose carries along when the subject moves; scoring a reposed model
  against it leaves out the shading change that world-fixed lights put on a moved surface.
- **alpha** — fraction of the samples that hit a surface.
- **labels** — point-sampled at the pixel centre: the per-face label of the first surface hit (0 = background),
  never blended, so every pixel holds exactly one label. (Antialiasing policy: masks are centre-sampled; rgb and
  alpha are area-averaged, so a mask edge can sit half a pixel from where alpha crosses 0.5.)
- **depth** — camera-space z of the centre hit (0 for background); **normal** — world-space geometric normal of
  the centre hit, flipped towards the camera.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import backend
from ..scan.mesh import TexturedMesh

LIGHTS = (((0.35, -0.8, 0.55), 0.55), ((-0.6, 0.4, 0.7), 0.25))  # (direction towards the light, intensity)
AMBIENT = 0.35


@dataclass
class GTView:
    rgb: np.ndarray      # (H,W,3) linear, background composited
    alpha: np.ndarray    # (H,W)
    labels: np.ndarray   # (H,W) uint8
    depth: np.ndarray    # (H,W) float32
    normal: np.ndarray   # (H,W,3) float32


def _mi_mesh(m: TexturedMesh, key: str):
    import mitsuba as mi
    pos, uv, faces, src = m.corner_split()
    props = mi.Properties()
    if m.texture is not None:
        refl = {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(m.texture, dtype=np.float32)),
                "filter_type": "bilinear", "wrap_mode": "clamp", "raw": True}
    else:
        refl = {"type": "mesh_attribute", "name": "vertex_color"}
    props["bsdf"] = mi.load_dict({"type": "diffuse", "reflectance": refl})
    mesh = mi.Mesh(key, len(pos), len(faces), props=props, has_vertex_normals=False,
                   has_vertex_texcoords=uv is not None)
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(np.ascontiguousarray(pos, dtype=np.float32).ravel())
    p["faces"] = mi.UInt32(np.ascontiguousarray(faces, dtype=np.uint32).ravel())
    if uv is not None:
        # lgs-mi / OBJ textures have v = 1 at the image top; Mitsuba reads v = 0 at the top
        p["vertex_texcoords"] = mi.Float(np.ascontiguousarray(np.stack([uv[:, 0], 1 - uv[:, 1]], 1),
                                                             dtype=np.float32).ravel())
    p.update()
    if m.texture is None:
        mesh.add_attribute("vertex_color", 3, mi.Float(np.ascontiguousarray(m.vertex_colors[src],
                                                                              dtype=np.float32).ravel()))
    return mesh


def irradiance(scene, n, active, shadow_ray):
    """Ambient plus the directional lights at normal ``n``; ``shadow_ray(l)`` the ray each light's shadow test
    traces in ``scene`` (a lit dataset's shading, and what ``mesh.relight`` relights colours with)."""
    import drjit as dr
    import mitsuba as mi
    light = mi.Float(AMBIENT)
    for direction, intensity in LIGHTS:
        l = dr.normalize(mi.Vector3f(*direction))
        cos = dr.maximum(dr.dot(n, l), 0.0)
        shadow = scene.ray_test(shadow_ray(l), active & (cos > 0))
        light += dr.select(shadow, 0.0, intensity * cos)
    return light


class GTScene:
    """A Mitsuba scene of meshes with per-face labels, rendered by :meth:`render`."""

    def __init__(self, meshes):
        backend.init()
        import mitsuba as mi
        meshes = list(meshes)
        if not meshes:
            raise ValueError("GTScene: no meshes")
        d = {"type": "scene"}
        for i, m in enumerate(meshes):
            d[f"mesh{i:03d}"] = _mi_mesh(m, f"mesh{i:03d}")
        self.scene = mi.load_dict(d)
        # shape order in the scene is not the dict order: map by id
        order = [int(s.id()[4:]) for s in self.scene.shapes()]
        offsets, labels, off = [], [], 0
        for i in order:
            offsets.append(off)
            labels.append(meshes[i].face_labels.astype(np.uint32))
            off += len(meshes[i].face_labels)
        self._offsets = mi.UInt32(np.array(offsets, dtype=np.uint32))
        self._labels = mi.UInt32(np.concatenate(labels))
        # triangles in the meshes' own order (what ``lit_as`` gathers) and each scene shape's first face there
        self.face_counts = tuple(len(m.faces) for m in meshes)
        first = np.concatenate([[0], np.cumsum(self.face_counts)[:-1]])
        self._first_face = mi.UInt32(np.array([first[i] for i in order], dtype=np.uint32))
        self._triangles = mi.Float(np.ascontiguousarray(
            np.concatenate([m.vertices[m.faces] for m in meshes]), dtype=np.float32).ravel())

    def _point(self, pi, first_face, active):
        """(point, geometric normal) in this scene of the hits ``pi`` of a scene of the same meshes whose shapes
        start at ``first_face`` (in the meshes' order): the same triangle, the same barycentrics."""
        import drjit as dr
        import mitsuba as mi
        f = (dr.gather(mi.UInt32, first_face, pi.shape_index, active) + pi.prim_index) * 9
        c = [mi.Point3f(*[dr.gather(mi.Float, self._triangles, f + 3 * k + i, active) for i in range(3)])
             for k in range(3)]
        u, v = pi.prim_uv.x, pi.prim_uv.y
        return (1 - u - v) * c[0] + u * c[1] + v * c[2], dr.normalize(dr.cross(c[1] - c[0], c[2] - c[0]))

    def render(self, camera, spp_side: int = 3, shading: str = "lit", background=(1.0, 1.0, 1.0),
               lit_as: "GTScene | None" = None) -> GTView:
        """``lit_as``: light each sample as its point is lit in that scene (module docstring; ``shading='lit'``)."""
        import drjit as dr
        import mitsuba as mi
        if shading not in ("lit", "albedo"):
            raise ValueError(f"shading must be 'lit' or 'albedo', got {shading!r}")
        if lit_as is not None and (shading != "lit" or lit_as.face_counts != self.face_counts):
            raise ValueError(f"lit_as: needs shading='lit' (got {shading!r}) and the same meshes (faces per mesh "
                             f"{lit_as.face_counts} vs {self.face_counts})")
        W, H = camera.width, camera.height
        op = lambda v: dr.opaque(mi.Float, float(v))
        r = [[op(camera.c2w[i, j]) for j in range(3)] for i in range(3)]
        eye = mi.Point3f(*[op(v) for v in camera.center])
        fwd = [op(v) for v in camera.forward]

        def rays(px, py):
            dc = mi.Vector3f((px - op(camera.cx)) / op(camera.fx), (py - op(camera.cy)) / op(camera.fy), 1.0)
            d = mi.Vector3f(*[r[i][0] * dc.x + r[i][1] * dc.y + r[i][2] * dc.z for i in range(3)])
            return mi.Ray3f(eye, dr.normalize(d))

        n_s = spp_side * spp_side
        idx = dr.arange(mi.UInt32, W * H * n_s)
        pix, sub = idx // n_s, idx % n_s
        px = mi.Float(pix % W) + (mi.Float(sub % spp_side) + 0.5) / spp_side
        py = mi.Float(pix // W) + (mi.Float(sub // spp_side) + 0.5) / spp_side
        ray = rays(px, py)
        si = self.scene.ray_intersect(ray)
        hit = si.is_valid()
        albedo = si.bsdf().eval_diffuse_reflectance(si, hit)
        front = dr.dot(si.n, ray.d) < 0           # the camera sees the side the geometric normal points to
        n = dr.select(front, si.n, -si.n)
        if lit_as is not None:
            x, n_there = lit_as._point(self.scene.ray_intersect_preliminary(ray), self._first_face, hit)
            n_there = dr.select(front, n_there, -n_there)
            albedo = albedo * irradiance(lit_as.scene, n_there, hit, lambda l: mi.Ray3f(x + 1e-4 * n_there, l))
        elif shading == "lit":
            albedo = albedo * irradiance(self.scene, n, hit, si.spawn_ray)
        bg = mi.Color3f(*[op(v) for v in background])
        col = dr.select(hit, albedo, bg)
        cov = dr.select(hit, 1.0, 0.0)
        rgb = mi.Color3f(*[dr.block_sum(c, n_s) / n_s for c in (col.x, col.y, col.z)])
        alpha = dr.block_sum(cov, n_s) / n_s

        # centre samples: labels, depth, normal
        cidx = dr.arange(mi.UInt32, W * H)
        cray = rays(mi.Float(cidx % W) + 0.5, mi.Float(cidx // W) + 0.5)
        pi = self.scene.ray_intersect_preliminary(cray)
        chit = pi.is_valid()
        lab = dr.gather(mi.UInt32, self._labels,
                        dr.gather(mi.UInt32, self._offsets, pi.shape_index, chit) + pi.prim_index, chit)
        lab = dr.select(chit, lab, 0)
        csi = pi.compute_surface_interaction(cray, mi.RayFlags.Minimal, chit)
        cn = dr.select(dr.dot(csi.n, cray.d) < 0, csi.n, -csi.n)
        z = dr.select(chit, pi.t * (cray.d.x * fwd[0] + cray.d.y * fwd[1] + cray.d.z * fwd[2]), 0.0)
        cn = dr.select(chit, cn, 0.0)
        dr.eval(rgb, alpha, lab, z, cn)
        return GTView(np.stack([np.asarray(c) for c in (rgb.x, rgb.y, rgb.z)], -1).reshape(H, W, 3),
                      np.asarray(alpha).reshape(H, W), np.asarray(lab).astype(np.uint8).reshape(H, W),
                      np.asarray(z, dtype=np.float32).reshape(H, W),
                      np.stack([np.asarray(c) for c in (cn.x, cn.y, cn.z)], -1).astype(np.float32).reshape(H, W, 3))
