"""LayeredScan: a clothed person as one textured mesh per layer, with labels, skinning weights and the body.

Labels (the dataset's mask values): 1 body (skin), 2 outer garment, 3 inner garment; the inner layer of the
decomposition is {1, 3}, the outer {2}. Built from a scene spec (``scenes/*.yaml``, see ``scenes/README.md``).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .garments import LABEL_BODY, LABEL_INNER, LABEL_OUTER, KINDS, build_garment, fix_penetration
from .mesh import TexturedMesh
from .textures import skin_colors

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

    def combined_meshes(self) -> list:
        """What the full views show: the garments, and the body without the faces they hide."""
        if self.hidden_body_faces is None or not self.hidden_body_faces.any():
            return self.meshes()
        keep = ~self.hidden_body_faces
        vid, inv = np.unique(self.body.faces[keep], return_inverse=True)
        b = self.body
        body = TexturedMesh(b.name, b.vertices[vid], inv.reshape(-1, 3), b.face_labels[keep],
                            vertex_colors=None if b.vertex_colors is None else b.vertex_colors[vid],
                            uv=b.uv, face_uv=None if b.face_uv is None else b.face_uv[keep], texture=b.texture)
        return [body] + list(self.garments)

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


def validate_spec(spec: dict) -> dict:
    """Check a scene spec and fill defaults; ValueError names the offending key."""
    from ..body.phenotype import check_phenotype, phenotype_preset
    from ..body.poses import pose_rotations
    from .textures import PATTERNS, parse_color
    if not isinstance(spec, dict):
        raise ValueError("scene spec: expected a mapping")
    known = {"name", "subject", "garments", "seed", "render", "description"}
    unknown = sorted(set(spec) - known)
    if unknown:
        raise ValueError(f"scene spec: unknown keys {unknown}; known: {sorted(known)}")
    if "name" not in spec or not str(spec["name"]).replace("_", "").replace("-", "").isalnum():
        raise ValueError("scene spec: 'name' is required (letters, digits, '_' or '-')")
    out = dict(spec)
    out.setdefault("seed", 0)
    subj = dict(spec.get("subject", {}))
    subj.setdefault("phenotype", "male")
    subj.setdefault("pose", "canonical")
    ph = subj["phenotype"]
    phenotype_preset(ph) if isinstance(ph, str) else check_phenotype(ph)
    pose_rotations(subj["pose"])
    tone = float(subj.get("skin_tone", 0.3))
    if not 0 <= tone <= 1:
        raise ValueError(f"subject.skin_tone: {tone} is outside [0, 1]")
    out["subject"] = subj
    gs = spec.get("garments", [])
    if not isinstance(gs, list):
        raise ValueError("scene spec: 'garments' must be a list")
    for i, g in enumerate(gs):
        if g.get("kind") == "makehuman":
            p = Path(str(g.get("path", "")))
            if not p.is_file() or p.suffix != ".mhclo":
                raise ValueError(f"garments[{i}].path: MakeHuman garment {str(p)!r} not found (a .mhclo file)")
            if g.get("layer", "outer") not in ("inner", "outer"):
                raise ValueError(f"garments[{i}].layer: must be 'inner' or 'outer'")
            continue
        if "kind" not in g or g["kind"] not in KINDS:
            raise ValueError(f"garments[{i}].kind: {g.get('kind')!r} is not one of {sorted(KINDS) + ['makehuman']}")
        t = g.get("texture", {})
        if t.get("pattern", "solid") not in PATTERNS:
            raise ValueError(f"garments[{i}].texture.pattern: {t.get('pattern')!r} is not one of {list(PATTERNS)}")
        for key in ("color", "color2"):
            if key in t:
                parse_color(t[key])
    kinds = [g.get("layer", "outer") if g["kind"] == "makehuman" else KINDS[g["kind"]][0] for g in gs]
    if kinds.count("outer") > 1:
        raise ValueError("scene spec: at most one outer garment")
    out["garments"] = gs
    return out


def load_spec(path) -> dict:
    import yaml
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: scene file not found")
    try:
        spec = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ValueError(f"{path}: not valid YAML ({e})") from None
    if isinstance(spec, dict):
        repo = Path(__file__).resolve().parents[2]
        for g in spec.get("garments", []) or []:
            if isinstance(g, dict) and g.get("kind") == "makehuman" and "path" in g:
                cands = [path.parent / g["path"], repo / g["path"], Path(g["path"])]
                g["path"] = str(next((c.resolve() for c in cands if c.is_file()), cands[0]))
    try:
        return validate_spec(spec)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
