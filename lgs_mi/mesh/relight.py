"""Colours learnt under a lit dataset's world-fixed lights, relit where a deformation moved the surface.

A generated dataset is lit by ambient light plus two directional lights with ray-traced shadows, fixed in the world
(``dataset.mitsuba_gt``: Lambertian, no view dependence), and its images are sRGB-encoded (``dataset.writer``). A
surfel's colour learnt there is therefore the encoding of its albedo times the irradiance E at its point of the
capture pose, c = srgb(ρ·E), so the same surfel on a moved mesh shows srgb(ρ·E') = srgb(srgb⁻¹(c)·E'/E) (what the
generator's scan shows when it is re-posed and lit again): the ratio applies in linear RGB, per channel, and every
SH band is scaled by the factor it gives the colour. Both irradiances are computed on the layer meshes the surfels
are bound to (``mesh.binding``): at the surfel's foot on its triangle, each light's shadow ray traced from ``offset``
along the posed mesh's area-weighted vertex normal interpolated there (so a faceted marching-cubes surface does not
shadow itself), the light's cosine taken with the surfel's own normal as the mesh carries it, turned to its
triangle's outer side (``shading_normals``): the surfels' normals were fitted to the images, the TSDF mesh's are smoothed over
centimetres, and on the 256² run's raised arms the surfels' normals scored 0.12 dB more (docs/animation.md,
"Relit in linear RGB"). In the pose the irradiance was computed in the ratio is 1 exactly and
every surfel keeps its bits. (Until 2026-12-24 the ratio's square root multiplied the encoded colour, an exponent
fitted on the raised arms that stood in for the encoding; the linear rule scores the same or up to 0.07 dB higher on
every pose measured: docs/animation.md, "Relit in linear RGB".)

Which meshes cast the shadows (``SHADOWS``): on the garment both layers (an arm shades the shirt), on the inner layer
its own mesh alone. The inner layer's colours under the garment were not learnt in the capture pose's light at all
(stage 2 completes them from the skin it saw), so the garment's shadow there, the ambient term alone, made ratios of
up to 3.3 wherever a pose or another garment uncovered them: a t-shirt tried on a body whose long sleeves had
covered its arms scored 22.75 dB masked in the capture pose against 25.46 for the colours as learnt, 25.48 with the
garment casting no shadow on the inner layer (docs/animation.md, "Relit by the dataset's lights").
"""
from __future__ import annotations

import numpy as np

from ..geometry import vertex_normals

# the layer meshes that cast the shadows on each layer (module docstring)
SHADOWS = {"inner": ("inner",), "outer": ("inner", "outer")}


def surface_frames(binding, vertices: np.ndarray) -> tuple:
    """(points, unit normals) of the bound surfels' feet on the mesh with ``vertices`` (same faces as at binding):
    the barycentric point of each surfel's triangle (clamped into it) and the area-weighted vertex normal there."""
    v = np.asarray(vertices, np.float64)
    f = binding.faces
    tri = f[binding.face]
    u = np.clip(binding.coords[:, 0, 0], 0.0, 1.0)
    w = np.clip(binding.coords[:, 1, 0], 0.0, 1.0)
    over = u + w > 1.0
    u[over], w[over] = u[over] / (u + w)[over], w[over] / (u + w)[over]
    bary = np.stack([1.0 - u - w, u, w], 1)
    points = np.einsum("nk,nkj->nj", bary, v[tri])
    n = np.einsum("nk,nkj->nj", bary, vertex_normals(v, f, unit=False)[tri])
    bad = np.linalg.norm(n, axis=1) < 1e-20
    a, b, c = (v[tri[bad, k]] for k in range(3))
    n[bad] = np.cross(b - a, c - a)
    return points, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def shading_normals(binding, vertices: np.ndarray) -> np.ndarray:
    """(N,3) the bound surfels' own unit normals on the mesh with ``vertices`` (the third axis of their rotation as
    ``binding.deform`` carries it), each turned to its triangle's outer side (a surfel has no front side). The side is
    the same in every pose: ``deform`` turns a surfel and its triangle by one rotation."""
    from ..geometry import quat_matrix
    from .binding import face_bases
    z = quat_matrix(np.asarray(binding.deform(vertices).quats.numpy(), np.float64))[:, :, 2]
    z /= np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-30)
    n = face_bases(vertices, binding.faces[binding.face])[:, :, 2]
    return np.where((np.einsum("ij,ij->i", z, n) < 0)[:, None], -z, z)


def irradiance_at(meshes, points: np.ndarray, normals: np.ndarray, offset: float,
                  shading: np.ndarray | None = None) -> np.ndarray:
    """(N,) the lit datasets' irradiance (``dataset.mitsuba_gt.irradiance``) at ``points`` with ``normals``, the
    shadows those of ``meshes`` ((V,3), (F,3) pairs), each shadow ray starting ``offset`` along the normal;
    ``shading``: other unit normals to take the lights' cosines with."""
    from .. import backend
    backend.init()
    import drjit as dr
    import mitsuba as mi

    from ..dataset.mitsuba_gt import GTScene, irradiance
    from ..scan.mesh import TexturedMesh
    scene = GTScene([TexturedMesh(f"m{i}", v, f, 1, vertex_colors=np.zeros_like(v))
                     for i, (v, f) in enumerate(meshes)]).scene
    x = mi.Point3f(*[mi.Float(np.ascontiguousarray(points[:, i], np.float32)) for i in range(3)])
    vec = lambda a: mi.Vector3f(*[mi.Float(np.ascontiguousarray(a[:, i], np.float32)) for i in range(3)])
    n = vec(normals)
    e = irradiance(scene, n if shading is None else vec(shading), dr.full(mi.Bool, True, len(points)),
                   lambda l: mi.Ray3f(x + offset * n, l))
    return np.asarray(e.numpy(), np.float64)


def layer_irradiance(bindings: dict, meshes: dict, offset: float, shadows: dict) -> dict:
    """{layer: (N,) irradiance of its bound surfels on ``meshes[layer]``}, the meshes (posed alike) named in
    ``shadows[layer]`` casting the shadows (``SHADOWS`` for the two layers), the cosines with the surfels' own
    normals (module docstring)."""
    out = {}
    for k, b in bindings.items():
        v = meshes[k][0]
        points, normals = surface_frames(b, v)
        out[k] = irradiance_at([meshes[m] for m in shadows[k]], points, normals, offset, shading_normals(b, v))
    return out


def shadow_offset(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Half the mesh's median edge length: where a shadow ray starts above the surface."""
    v = np.asarray(vertices, np.float64)
    e = np.linalg.norm(v[faces[:, [1, 2, 0]]] - v[faces], axis=2)
    return 0.5 * float(np.median(e))


def relight(clouds: dict, light: dict, learnt: dict) -> tuple:
    """({layer: cloud relit}, the irradiance ratios' percentiles 5, 50, 95 over all layers): each cloud's sRGB colours
    re-lit from ``learnt[layer]``, the irradiance where they were learnt, to ``light[layer]``, in linear RGB
    (module docstring)."""
    ratio = {k: light[k] / learnt[k] for k in clouds}
    return ({k: c.with_radiance_scaled(encoded_gain(c.rgb_numpy(), ratio[k])) for k, c in clouds.items()},
            [float(q) for q in np.percentile(np.concatenate(list(ratio.values())), [5, 50, 95])])


def encoded_gain(rgb: np.ndarray, ratio: np.ndarray) -> np.ndarray:
    """(N,3) the factors that take sRGB colours ``rgb`` (N,3) to srgb(srgb⁻¹(rgb)·ratio), ``ratio`` (N,): exactly
    the ratio where the encoding is linear (dark colours, and a colour of 0), 1 where the ratio is 1; a colour above 1
    (an SH colour is not bounded) takes the factor of 1, where the encoding ends."""
    from ..dataset.writer import linear_to_srgb
    from ..scan.textures import srgb_to_linear
    c = np.clip(np.asarray(rgb, np.float64), 0.0, 1.0)
    r = np.asarray(ratio, np.float64).reshape(-1, 1)
    lit = linear_to_srgb(srgb_to_linear(c) * r)
    gain = np.where(c > 1e-6, lit / np.maximum(c, 1e-6), r)
    return np.where(r == 1.0, 1.0, gain)        # the round trip through the encoding is not bit-exact
