"""LayeredScan: a clothed person as one textured mesh per layer, with labels, skinning weights and the body.

Labels (the dataset's mask values): 1 body (skin), 2 outer garment, 3 inner garment; the inner layer of the
decomposition is {1, 3}, the outer {2}. Built from a scene spec (``scenes/*.yaml``, see ``scenes/README.md``).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..schema import coerce, merge, ranged, read_yaml
from .garments import LABEL_BODY, LABEL_INNER, LABEL_OUTER, KINDS, build_garment, fix_penetration
from .mesh import TexturedMesh
from .textures import PATTERNS, skin_colors

LABELS = {0: "background", LABEL_BODY: "body", LABEL_OUTER: "outer_garment", LABEL_INNER: "inner_garment"}
LAYERS = {"inner": [LABEL_BODY, LABEL_INNER], "outer": [LABEL_OUTER]}


@dataclass
class LayeredScan:
    name: str
    body: TexturedMesh
    garments: list
    body_instance: object = None
    spec: dict = field(default_factory=dict)
    checks: dict = field(default_factory=dict)
    hidden_body_faces: np.ndarray | None = None  # body faces a tight real garment hides (combined scan only)

    def meshes(self) -> list:
        return [self.body] + list(self.garments)

    def combined_meshes(self, positions_from: "LayeredScan | None" = None) -> list:
        """What the full views show: the garments, and the body without the faces they hide. ``positions_from``:
        the same subject in another pose (same meshes, same vertex counts): these faces at its vertex positions."""
        mine = self.meshes()
        if positions_from is None:
            pos = [m.vertices for m in mine]
        else:
            pos = [m.vertices for m in positions_from.meshes()]
            if [len(p) for p in pos] != [len(m.vertices) for m in mine]:
                raise ValueError(f"positions_from: scan {positions_from.name!r} has other meshes than {self.name!r} "
                                 f"(vertices per mesh {[len(p) for p in pos]} vs {[len(m.vertices) for m in mine]})")
        moved = [m if p is m.vertices else dataclasses.replace(m, vertices=p) for m, p in zip(mine, pos)]
        if self.hidden_body_faces is None or not self.hidden_body_faces.any():
            return moved
        keep = ~self.hidden_body_faces
        vid, inv = np.unique(self.body.faces[keep], return_inverse=True)
        b = moved[0]
        body = TexturedMesh(b.name, b.vertices[vid], inv.reshape(-1, 3), b.face_labels[keep],
                            vertex_colors=None if b.vertex_colors is None else b.vertex_colors[vid],
                            uv=b.uv, face_uv=None if b.face_uv is None else b.face_uv[keep], texture=b.texture)
        return [body] + moved[1:]

    def layer_meshes(self, layer: str) -> list:
        if layer == "inner":
            return [self.body] + [g for g in self.garments if g.meta.get("layer") == "inner"]
        if layer == "outer":
            return [g for g in self.garments if g.meta.get("layer") == "outer"]
        if layer == "body":
            return [self.body]
        raise ValueError(f"unknown layer {layer!r}")

    def export(self, out_dir) -> dict:
        """Combined scan (PLY with per-face labels) and each layer alone (OBJ + texture where textured)."""
        import trimesh
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        files = {}
        ms = self.combined_meshes()
        off = np.cumsum([0] + [len(m.vertices) for m in ms])
        v = np.concatenate([m.vertices for m in ms])
        f = np.concatenate([m.faces + o for m, o in zip(ms, off)])
        cols = np.concatenate([m.sample_vertex_colors() for m in ms])
        lab = np.concatenate([m.face_labels for m in ms])
        trimesh.Trimesh(v, f, vertex_colors=(np.clip(cols, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8),
                        process=False).export(out / "scan.ply")
        np.savez_compressed(out / "scan.labels.npz", face_labels=lab)
        files["scan"] = "scan.ply"
        layers = []
        for m in self.meshes():
            ext = ".obj" if m.texture is not None else ".ply"
            m.export(out / f"{m.name}{ext}")
            files[m.name] = f"{m.name}{ext}"
            layers.append({"name": m.name, "file": f"{m.name}{ext}", "label": int(m.face_labels[0]),
                           "layer": m.meta.get("layer", "inner")})
        (out / "scan.json").write_text(json.dumps({"name": self.name, "spec": self.spec, "layers": layers,
                                                   "checks": self.checks}, indent=1, default=str))
        return files


def build_scan(spec: dict, texture_size: int = 1024) -> LayeredScan:
    """Build a LayeredScan from a scene spec dict (validated before any heavy work)."""
    from ..body import body_model
    spec = validate_spec(spec)
    subj = spec["subject"]
    bm = body_model()
    b = bm.instance(subj["phenotype"], subj["pose"])
    body = TexturedMesh("body", b.vertices, b.faces, LABEL_BODY,
                        vertex_colors=skin_colors(b.rest_vertices, float(subj.get("skin_tone", 0.3)), spec["seed"]),
                        weights=b.weights, meta={"layer": "inner", "rest_vertices": b.rest_vertices})
    normals = body.vertex_normals()
    garments, checks = [], {}
    hidden = np.zeros(len(b.faces), bool)
    for g in [g for g in spec["garments"] if g["kind"] == "makehuman"]:
        from .makehuman import load_mhclo_garment
        base = bm.base_mesh()
        posed, rest = base.base_vertices(b.phenotype, subj["pose"])
        layer = g.get("layer", "outer")
        gm, delete = load_mhclo_garment(g["path"], posed, rest, base.weights,
                                        label=LABEL_OUTER if layer == "outer" else LABEL_INNER, layer=layer)
        hide_v = np.isin(bm.base_vertex_index(), delete)
        hidden |= hide_v[b.faces].any(1)
        checks[f"{gm.name}_hidden_body_vertices"] = int(hide_v.sum())
        garments.append(gm)
    # inner garments first, then outer, each a little further out than what it covers
    order = sorted([g for g in spec["garments"] if g["kind"] != "makehuman"],
                   key=lambda g: KINDS[g["kind"]][0] == "outer")
    for i, g in enumerate(order):
        extra = 0.0
        if KINDS[g["kind"]][0] == "outer" and any(KINDS[x["kind"]][0] == "inner" for x in order):
            extra = 0.006  # clear the inner garment's shell
        gm = build_garment(b, bm, g["kind"], g.get("texture", {}), looseness=g.get("looseness"),
                           thickness=g.get("thickness"), seed=spec["seed"] + i, texture_size=texture_size,
                           extra_offset=extra)
        gm, left = fix_penetration(b, gm, normals)
        checks[f"{gm.name}_body_penetrations"] = int(left)
        garments.append(gm)
    return LayeredScan(spec["name"], body, garments, b, spec, checks, hidden)


HEX = r"#[0-9a-fA-F]{6}"


@dataclass
class TextureSpec:
    """A garment's ``texture`` block (``scenes/README.md``)."""
    pattern: str = ranged("solid", choices=PATTERNS)
    color: str = ranged("#3060a0", lo=None, pattern=HEX, hint="an sRGB hex colour '#rrggbb'")
    color2: str = ranged("#f0f0f0", lo=None, pattern=HEX, hint="an sRGB hex colour '#rrggbb'")
    text: str = "LGS-MI"
    period: float = ranged(0.04, lo=0.0, hi=1.0, lo_open=True)       # metres
    print_width: float = ranged(0.12, lo=0.0, hi=1.0, lo_open=True)  # metres


@dataclass
class GarmentSpec:
    """A procedural garment (``kind`` one of ``KINDS``)."""
    kind: str = ranged("tshirt", choices=tuple(KINDS))
    texture: TextureSpec = field(default_factory=TextureSpec)
    looseness: float | None = ranged(None, hi=0.2)                    # metres added at the hem
    thickness: float | None = ranged(None, lo=0.0, hi=0.05, lo_open=True, hi_open=True)   # shell, metres


@dataclass
class MakeHumanSpec:
    """A real garment: a MakeHuman ``.mhclo`` file."""
    kind: str = ranged("makehuman", choices=("makehuman",))
    path: str = ""
    layer: str = ranged("outer", choices=("inner", "outer"))


@dataclass
class SubjectSpec:
    """The ``subject`` block; ``phenotype`` and ``pose`` are a name or a mapping, checked by the body model."""
    phenotype: object = "male"
    pose: object = "canonical"
    skin_tone: float = ranged(0.3, hi=1.0)


@dataclass
class SceneSpec:
    name: str = ranged("", lo=None, pattern=r"[A-Za-z0-9_-]+", hint="a name of letters, digits, '_' or '-'")
    description: str = ""
    seed: int = 0
    subject: dict = field(default_factory=dict)
    garments: list = field(default_factory=list)
    render: dict = field(default_factory=dict)


def validate_spec(spec: dict, where: str = "scene spec") -> dict:
    """Check a scene spec, every key typed and ranged, and fill defaults; ValueError names ``where``, the key,
    the value and what is allowed."""
    from ..body.phenotype import check_phenotype, phenotype_preset
    from ..body.poses import pose_rotations
    if not isinstance(spec, dict):
        raise ValueError(f"{where}: expected a mapping (name, subject, garments, ...), got {type(spec).__name__}")
    known = {f.name for f in dataclasses.fields(SceneSpec)}
    unknown = sorted(set(spec) - known)
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown}; known: {sorted(known)}")
    if "name" not in spec:
        raise ValueError(f"{where}: 'name' is required (letters, digits, '_' or '-')")
    out = dict(spec)
    for key in ("name", "description", "seed"):
        if key in spec:
            f = next(x for x in dataclasses.fields(SceneSpec) if x.name == key)
            out[key] = coerce(spec[key], {"name": str, "description": str, "seed": int}[key], f.metadata.get("rule"),
                              f"{where}: {key}")
    out.setdefault("seed", 0)
    subj = spec.get("subject", {})
    if not isinstance(subj, dict):
        raise ValueError(f"{where}: subject: expected a mapping (phenotype, pose, skin_tone), got "
                         f"{type(subj).__name__}")
    unknown = sorted(set(subj) - {f.name for f in dataclasses.fields(SubjectSpec)})
    if unknown:
        raise ValueError(f"{where}: subject: unknown keys {unknown}; known: ['phenotype', 'pose', 'skin_tone']")
    subj = dict(subj)
    subj.setdefault("phenotype", "male")
    subj.setdefault("pose", "canonical")
    try:
        ph = subj["phenotype"]
        if isinstance(ph, str):
            phenotype_preset(ph)
        elif isinstance(ph, dict):
            check_phenotype(ph)
        else:
            raise ValueError(f"expected a preset name or a mapping of values, got {type(ph).__name__}")
    except ValueError as e:
        raise ValueError(f"{where}: subject.phenotype: {e}") from None
    if not isinstance(subj["pose"], (str, dict)):
        raise ValueError(f"{where}: subject.pose: expected a pose name or a mapping of bone rotations, got "
                         f"{type(subj['pose']).__name__}")
    try:
        pose_rotations(subj["pose"])
    except ValueError as e:
        raise ValueError(f"{where}: subject.pose: {e}") from None
    if "skin_tone" in subj:
        merge(SubjectSpec(), {"skin_tone": subj["skin_tone"]}, where, prefix="subject.")
    out["subject"] = subj
    gs = spec.get("garments", [])
    if not isinstance(gs, list):
        raise ValueError(f"{where}: garments: expected a list of garment mappings, got {type(gs).__name__}")
    layers = []
    for i, g in enumerate(gs):
        at = f"garments[{i}]."
        if not isinstance(g, dict):
            raise ValueError(f"{where}: garments[{i}]: expected a mapping (kind, texture, ...), got {g!r}; e.g. "
                             f"{{kind: tshirt}}")
        if g.get("kind") == "makehuman":
            m = merge(MakeHumanSpec(), g, where, prefix=at)
            p = Path(m.path)
            if not p.is_file() or p.suffix != ".mhclo":
                raise ValueError(f"{where}: {at}path: MakeHuman garment {m.path!r} not found (a .mhclo file)")
            layers.append(m.layer)
            continue
        if "kind" not in g:
            raise ValueError(f"{where}: {at}kind: required; one of {sorted(KINDS) + ['makehuman']}")
        merge(GarmentSpec(), g, where, prefix=at)
        layers.append(KINDS[g["kind"]][0])
    if layers.count("outer") > 1:
        raise ValueError(f"{where}: garments: at most one outer garment, got {layers.count('outer')}")
    mh_outer = [i for i, (g, x) in enumerate(zip(gs, layers)) if g.get("kind") == "makehuman" and x == "outer"]
    if mh_outer and "inner" in layers:
        # a .mhclo garment is fitted to the body alone, so procedural inner garments (built around the body
        # too) would cut through it or cover it: trousers hide a suit's pants, shorts poke through them
        raise ValueError(f"{where}: garments[{mh_outer[0]}]: a MakeHuman outer garment is fitted to the bare body, "
                         f"so it cannot be worn over inner garments (garments "
                         f"{[i for i, x in enumerate(layers) if x == 'inner']}); drop them")
    out["garments"] = gs
    if not isinstance(spec.get("render", {}), dict):
        raise ValueError(f"{where}: render: expected a mapping of camera-rig settings (dataset.rig.RigConfig)")
    return out


def load_spec(path) -> dict:
    path = Path(path)
    spec = read_yaml(path, "a mapping (name, subject, garments, ...)")
    repo = Path(__file__).resolve().parents[2]
    for g in spec.get("garments", []) or []:
        if isinstance(g, dict) and g.get("kind") == "makehuman" and isinstance(g.get("path"), str):
            cands = [path.parent / g["path"], repo / g["path"], Path(g["path"])]
            g["path"] = str(next((c.resolve() for c in cands if c.is_file()), cands[0]))
    return validate_spec(spec, str(path))
