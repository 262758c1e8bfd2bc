"""Procedural garments cut from body regions: offset shells with thickness, a looseness profile, closed hems,
low-frequency wrinkles, and UV textures baked from rest-space patterns.

A garment is built in the body's rest frame: the faces of its body parts (hems cut by height), their vertices
pushed out along the rest normals by ``offset(v) = base + looseness·profile(v) + wrinkle(v)`` where ``profile``
runs from 0 at the garment's top (tight at the shoulders / waist) to 1 at its hem. The outer surface, an inner
surface ``thickness`` below it (reversed) and rim strips along every boundary loop make one closed shell, so hems
have visible thickness. The shell reuses the body's skinning weights vertex for vertex, so it poses with the body;
:func:`fix_penetration` then pushes garment vertices out wherever a posed body vertex would poke through.
"""
from __future__ import annotations

import numpy as np

from ..body.model import PART_NAMES
from .mesh import TexturedMesh
from .textures import bake_texture, pattern_colors

LABEL_BODY, LABEL_OUTER, LABEL_INNER = 1, 2, 3

_ARMS_UP = ["upper_arm_l", "upper_arm_r"]
_ARMS_LO = ["forearm_l", "forearm_r"]
_LEGS_UP = ["thigh_l", "thigh_r"]
_LEGS_LO = ["shin_l", "shin_r"]
# kind: (layer, parts, default base offset m, looseness m, thickness m)
KINDS = {
    "tshirt": ("outer", ["torso_upper", "torso_lower"] + _ARMS_UP, 0.012, 0.018, 0.004),
    "longsleeve": ("outer", ["torso_upper", "torso_lower"] + _ARMS_UP + _ARMS_LO, 0.012, 0.016, 0.004),
    "sweater": ("outer", ["torso_upper", "torso_lower"] + _ARMS_UP + _ARMS_LO, 0.018, 0.025, 0.008),
    "tanktop": ("inner", ["torso_upper", "torso_lower"], 0.004, 0.004, 0.002),
    "trousers": ("inner", ["pelvis", "torso_lower"] + _LEGS_UP + _LEGS_LO, 0.006, 0.012, 0.003),
    "shorts": ("inner", ["pelvis", "torso_lower"] + _LEGS_UP, 0.006, 0.012, 0.003),
}


def _region(body, kind: str) -> np.ndarray:
    """Boolean face mask of the garment region on the rest body, with hems cut by rest height."""
    layer, parts, *_ = KINDS[kind]
    ids = [PART_NAMES.index(p) for p in parts]
    mask = np.isin(body.face_part, ids)
    rv = body.rest_vertices
    fz = rv[body.faces].mean(1)[:, 2]
    fpart = body.face_part
    z_of = lambda names: rv[np.isin(body.vertex_part, [PART_NAMES.index(n) for n in names]), 2]
    waist_lo, waist_hi = z_of(["torso_lower"]).min(), z_of(["torso_lower"]).max()
    if kind in ("trousers", "shorts"):
        # waistband halfway up the lower torso
        mask &= ~((fpart == PART_NAMES.index("torso_lower")) & (fz > 0.5 * (waist_lo + waist_hi)))
    if kind == "shorts":
        th = z_of(["thigh_l"])
        mask &= ~(np.isin(fpart, [PART_NAMES.index(p) for p in _LEGS_UP]) & (fz < th.min() + 0.45 * np.ptp(th)))
    if layer == "outer" or kind == "tanktop":
        # a straight hem a little above the hips, instead of the skinning-weight boundary that dips to the crotch
        hip = rv[body.vertex_part == PART_NAMES.index("pelvis"), 2].mean()
        mask &= ~(np.isin(fpart, [PART_NAMES.index("torso_lower"), PART_NAMES.index("pelvis")]) & (fz < hip + 0.03))
    if kind in ("tshirt",):
        ua = z_of(["upper_arm_l"])
        mask &= ~(np.isin(fpart, [PART_NAMES.index(p) for p in _ARMS_UP]) & (fz < ua.min() + 0.45 * np.ptp(ua)))
    if kind in ("longsleeve", "sweater"):
        fa = z_of(["forearm_l"])
        mask &= ~(np.isin(fpart, [PART_NAMES.index(p) for p in _ARMS_LO]) & (fz < fa.min() + 0.15 * np.ptp(fa)))
    return mask


def _largest_component(faces_sel: np.ndarray, faces: np.ndarray) -> np.ndarray:
    import trimesh
    idx = np.nonzero(faces_sel)[0]
    groups = trimesh.graph.connected_components(trimesh.graph.face_adjacency(faces[idx]), nodes=np.arange(len(idx)))
    keep = np.zeros(len(faces), bool)
    for g in groups:
        if len(g) >= 0.02 * len(idx):  # keep the garment pieces, drop slivers
            keep[idx[g]] = True
    return keep


def _boundary_edges(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(e, 1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return e[cnt[inv] == 1]  # oriented as in the faces


def build_garment(body, bm, kind: str, texture: dict, *, looseness: float | None = None,
                  thickness: float | None = None, wrinkles: float = 0.003, seed: int = 0,
                  texture_size: int = 1024, extra_offset: float = 0.0) -> TexturedMesh:
    """A garment shell for ``body`` (BodyInstance) from the body model ``bm`` (for UVs)."""
    if kind not in KINDS:
        raise ValueError(f"unknown garment kind {kind!r}; known: {sorted(KINDS)}")
    layer, _, base, loose_d, thick_d = KINDS[kind]
    loose = loose_d if looseness is None else float(looseness)
    thick = thick_d if thickness is None else float(thickness)
    if loose < 0 or not 0 < thick < 0.05:
        raise ValueError(f"garment {kind}: looseness must be >= 0 and thickness in (0, 0.05) m")
    sel = _largest_component(_region(body, kind), body.faces)
    f_body = np.nonzero(sel)[0]
    vid = np.unique(body.faces[f_body])
    remap = -np.ones(len(body.rest_vertices), np.int64)
    remap[vid] = np.arange(len(vid))
    faces = remap[body.faces[f_body]]
    body_mesh = TexturedMesh("b", body.rest_vertices, body.faces, 0, vertex_colors=np.zeros_like(body.rest_vertices))
    n_rest = body_mesh.vertex_normals()[vid]
    p_rest = body.rest_vertices[vid]
    z = p_rest[:, 2]
    profile = (z.max() - z) / max(np.ptp(z), 1e-6)
    rng = np.random.default_rng(seed)
    k = rng.normal(0, 9.0, (5, 3))
    ph = rng.uniform(0, 2 * np.pi, 5)
    wr = wrinkles * sum(np.sin(p_rest @ k[i] + ph[i]) for i in range(5)) / np.sqrt(5)
    offset = base + extra_offset + loose * profile ** 1.5 + wr * (0.3 + profile)
    outer = p_rest + n_rest * offset[:, None]
    inner = p_rest + n_rest * np.maximum(offset - thick, 0.5 * base)[:, None]
    nv = len(vid)
    # shell: outer faces, inner faces reversed, rims along boundary edges
    be = _boundary_edges(faces)
    rim = np.concatenate([np.stack([be[:, 1], be[:, 0], be[:, 0] + nv], 1),
                          np.stack([be[:, 1], be[:, 0] + nv, be[:, 1] + nv], 1)])
    all_faces = np.concatenate([faces, faces[:, ::-1] + nv, rim])
    verts_rest = np.concatenate([outer, inner])
    # UVs: the body's chart coordinates per corner (outer and inner share them; rims reuse their edge corners)
    fuv = bm.face_uv[f_body]
    corner_uv = bm.uv
    vert_uv_idx = np.zeros(nv, np.int64)
    vert_uv_idx[faces.ravel()] = fuv.ravel()
    all_fuv = np.concatenate([fuv, fuv[:, ::-1], np.stack([vert_uv_idx[be[:, 1]], vert_uv_idx[be[:, 0]],
                                                          vert_uv_idx[be[:, 0]]], 1),
                              np.stack([vert_uv_idx[be[:, 1]], vert_uv_idx[be[:, 0]], vert_uv_idx[be[:, 1]]], 1)])
    chest = _chest_point(body)
    normals_all = np.concatenate([n_rest, -n_rest])
    tex = bake_texture(verts_rest, normals_all, corner_uv, all_faces, all_fuv,
                       lambda p, n: pattern_colors(p, n, texture, chest), size=texture_size)
    weights = np.concatenate([body.weights[vid], body.weights[vid]])
    label = LABEL_OUTER if layer == "outer" else LABEL_INNER
    g = TexturedMesh(kind, body.skin(verts_rest, weights), all_faces, label, uv=corner_uv, face_uv=all_fuv,
                     texture=tex, weights=weights,
                     meta={"kind": kind, "layer": layer, "rest_vertices": verts_rest, "body_vertex": np.concatenate([vid, vid]),
                           "outer_faces": len(faces), "offset": offset, "thickness": thick})
    return g


def _chest_point(body) -> np.ndarray:
    rv = body.rest_vertices
    up = rv[body.vertex_part == PART_NAMES.index("torso_upper")]
    # the print sits on the left chest, clear of the UV seam on the midline
    c = np.array([np.median(up[:, 0]) + 0.07, up[:, 1].min(), np.percentile(up[:, 2], 60)])
    return c


def penetrations(body_vertices: np.ndarray, body_normals: np.ndarray, garment: TexturedMesh, covered: np.ndarray,
                 max_dist: float = 0.12) -> np.ndarray:
    """Indices (into ``covered``) of posed body vertices that poke through the garment.

    A vertex pokes through when the ray from it along its normal first meets the garment's outer surface from
    the inside (the vertex lies within the garment's thickness), or when the garment's inner-surface vertex made
    from it lies behind the body surface ((g_inner − b)·n < 0), which catches a body vertex outside the garment.
    """
    import mitsuba as mi

    from ..dataset.mitsuba_gt import GTScene
    sc = GTScene([TexturedMesh("g", garment.vertices, garment.faces, 1, vertex_colors=np.zeros_like(garment.vertices))])
    # start just off the surface, nudged sideways by 10 µm so rays along the mirror plane (x = 0) do not run
    # exactly through the garment's mesh edges there (Embree may then miss both triangles)
    d = body_normals[covered]
    side = np.cross(d, [0.267, 0.535, 0.802])
    p = body_vertices[covered] + 1e-4 * d + 1e-5 * side
    ray = mi.Ray3f(mi.Point3f(*[mi.Float(p[:, i].astype(np.float32)) for i in range(3)]),
                   mi.Vector3f(*[mi.Float(d[:, i].astype(np.float32)) for i in range(3)]))
    ray.maxt = max_dist
    pi = sc.scene.ray_intersect_preliminary(ray)
    hit = np.asarray(pi.is_valid())
    prim = np.asarray(pi.prim_index)
    F_out = garment.meta["outer_faces"]
    vid = garment.meta["body_vertex"]
    nv = len(vid) // 2
    # an outer-surface hit counts when the ray meets it from inside the shell (the vertex sits inside the
    # garment's thickness); meeting an outer surface from outside is another stretch of garment in front — a
    # fold, or the garment of another body part in contact (thigh against belly, arm against torso) — not a
    # pierced garment
    fo = garment.faces[np.clip(prim, 0, len(garment.faces) - 1)]
    gv = garment.vertices
    fn = np.cross(gv[fo[:, 1]] - gv[fo[:, 0]], gv[fo[:, 2]] - gv[fo[:, 0]])
    outer_first = hit & (prim < F_out) & ((fn * d).sum(1) > 0)
    inner_of = -np.ones(len(body_vertices), np.int64)
    inner_of[vid[nv:]] = np.arange(nv, 2 * nv)
    gi = garment.vertices[inner_of[covered]]
    behind = ((gi - body_vertices[covered]) * body_normals[covered]).sum(1) < 0
    return np.nonzero(outer_first | behind)[0]


def interior_vertices(garment: TexturedMesh, rings: int = 3) -> np.ndarray:
    """Body vertices under the garment, without the ``rings`` vertex rings next to its hems (where a ray along
    the body normal may leave past the hem legitimately)."""
    vid = garment.meta["body_vertex"]
    nv = len(vid) // 2
    faces = garment.faces[:garment.meta["outer_faces"]]
    near = np.zeros(nv, bool)
    near[np.unique(_boundary_edges(faces))] = True
    for _ in range(rings):
        near = _grow(near, faces)
    return np.unique(vid[:nv][~near])


def _grow(mask: np.ndarray, faces: np.ndarray) -> np.ndarray:
    out = mask.copy()
    touched = mask[faces].any(1)
    out[faces[touched].ravel()] = True
    return out


def _near(points: np.ndarray, targets: np.ndarray, radius: float) -> np.ndarray:
    """Which ``points`` lie within ``radius`` of any of ``targets`` (chunked brute force)."""
    out = np.zeros(len(points), bool)
    for i in range(0, len(targets), 256):
        d2 = ((points[:, None, :] - targets[None, i:i + 256, :]) ** 2).sum(-1)
        out |= (d2 < radius * radius).any(1)
    return out


def fix_penetration(body, garment: TexturedMesh, body_normals: np.ndarray, iterations: int = 10,
                    posed_iterations: int = 10, step: float = 0.004):
    """Push the garment out where posed body vertices poke through; returns (garment, remaining count).

    First in the rest frame (garment vertices within 3 cm of a poking vertex move along their rest normals and
    the garment is re-posed), which keeps the garment a skinned copy of its rest shape; what LBS still folds
    through (armpits with raised arms, crotch in deep bends) is then pushed in the posed frame along the posed body
    normals. The rest shape (``meta['rest_vertices']``) is what canonical re-posing uses.
    """
    vid = garment.meta["body_vertex"]
    nv = len(vid) // 2
    covered = interior_vertices(garment)
    rest = garment.meta["rest_vertices"].copy()
    body_mesh = TexturedMesh("b", body.rest_vertices, body.faces, 0, vertex_colors=np.zeros_like(body.rest_vertices))
    n_rest = body_mesh.vertex_normals()

    def rebuild(vertices, rest_vertices):
        meta = dict(garment.meta)
        meta["rest_vertices"] = rest_vertices.copy()
        return TexturedMesh(garment.name, vertices, garment.faces, garment.face_labels, uv=garment.uv,
                            face_uv=garment.face_uv, texture=garment.texture, weights=garment.weights, meta=meta)

    g = garment
    for it in range(iterations + posed_iterations):
        bad = penetrations(body.vertices, body_normals, g, covered)
        if len(bad) == 0:
            return g, 0
        bad_body = covered[bad]
        if it < iterations:
            push = _near(rest[:nv], body.rest_vertices[bad_body], 0.03)
            idx = np.concatenate([np.nonzero(push)[0], np.nonzero(push)[0] + nv])
            rest[idx] += n_rest[vid[idx]] * step
            g = rebuild(body.skin(rest, g.weights), rest)
        else:
            posed = g.vertices.copy()
            # near a poking vertex, or made from it (LBS can slide a garment vertex away from its source)
            push = _near(posed[:nv], body.vertices[bad_body], 0.03) | np.isin(vid[:nv], bad_body)
            idx = np.concatenate([np.nonzero(push)[0], np.nonzero(push)[0] + nv])
            posed[idx] += body_normals[vid[idx]] * step
            g = rebuild(posed, rest)
    return g, len(penetrations(body.vertices, body_normals, g, covered))
