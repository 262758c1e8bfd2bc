"""What a batch runs: its subjects, each a name, an input, its settings and its steps, read and checked before any
task starts (a bad argument or list file stops the batch with an error naming it; a bad dataset fails only its
subject, in its first task).

- ``decompose``: dataset folders, or a subjects file (YAML) ``subjects: [{data: DIR, name: N, set: [K=V ...]}]``
  (paths relative to the file; ``set`` after the batch's ``--set``), or a ``batch render`` folder (its finished
  datasets); steps ``stage1 mesh stage2 stage3 stage4 layers``.
- ``render``: scene specs (``scenes/*.yaml``), variation files (``base: SCENE.yaml`` + ``vary: {key: [values]}``:
  every combination, ``key`` a dotted path into the spec such as ``subject.phenotype``), scan files
  (PLY / OBJ / GLB, or a 4D-DRESS frame's ``mesh-fNNNNN.pkl``), ``lgs-mi scan`` folders, 4D-DRESS take folders
  (every frame), and collection folders (every scan file or scan folder inside, e.g. THuman2.0's
  ``0000/0000.obj``, and every 4D-DRESS take below); one step ``dataset``.
- ``tryon``: every body run × garment run (not a run with itself), each a run folder or a ``batch decompose``
  folder (its finished runs); one step ``tryon``.
"""
from __future__ import annotations

import copy
import dataclasses
import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..schema import read_yaml

SCAN_SUFFIXES = (".ply", ".obj", ".glb")
RESERVED = {"logs", "manifest.json", "manifest.json.tmp", "summary.txt", "summary.html"}   # the batch folder's own


@dataclass
class Subject:
    name: str
    source: str               # where it came from, for messages and the summary
    steps: tuple
    job: dict = field(default_factory=dict)    # what the worker needs (absolute paths, settings), JSON-able
    settings: dict = field(default_factory=dict)
    inputs: tuple = ()        # the files and folders its input hash covers (absolute)


def _unique(subjects: list, hint: str) -> list:
    seen = {}
    for s in subjects:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.+-]*", s.name) or s.name in RESERVED or ".old-" in s.name \
                or s.name.endswith(".partial"):
            raise ValueError(f"subject name {s.name!r} ({s.source}): letters, digits, '_', '.', '+' or '-', starting "
                             f"with a letter or digit, and not one of the batch folder's own names {sorted(RESERVED)}")
        if s.name in seen:
            raise ValueError(f"two subjects are named {s.name!r} ({seen[s.name]} and {s.source}); {hint}")
        seen[s.name] = s.source
    if not subjects:
        raise ValueError("batch: no subjects given")
    return subjects


def batch_outputs(folder: Path, kind: str):
    """The subject folders of an earlier batch (``DIR/manifest.json`` of ``kind``) whose every step is done, or None
    when ``folder`` is not a batch folder: a batch's outputs are the next batch's inputs."""
    from .manifest import read_manifest
    m = folder / "manifest.json"
    if not m.is_file():
        return None
    d = read_manifest(m)
    if d.get("kind") != kind:
        raise ValueError(f"{folder}: a batch of kind {d.get('kind')!r}; give a '{kind}' batch folder or its "
                         f"subjects' folders")
    return [folder / n for n, sub in d.get("subjects", {}).items()
            if all(r.get("state") == "done" for r in sub["steps"].values())]


def decompose_subjects(inputs, preset: str, sets=()) -> list:
    """Dataset folders and subjects files -> Subjects; every subject's settings are resolved (and so checked) now."""
    from ..pipeline.decompose import STEPS, decompose_config
    entries = []
    for inp in inputs:
        p = Path(inp)
        if p.is_file() and p.suffix.lower() in (".yaml", ".yml", ".json"):
            d = read_yaml(p, "a mapping with 'subjects': a list of {data, name, set}")
            subs = d.get("subjects")
            unknown = sorted(set(d) - {"subjects"})
            if unknown or not isinstance(subs, list) or not subs:
                raise ValueError(f"{p}: expected 'subjects:' a non-empty list of {{data, name, set}}"
                                 + (f"; unknown keys {unknown}" if unknown else ""))
            for i, e in enumerate(subs):
                where = f"{p}: subjects[{i}]"
                if not isinstance(e, dict) or "data" not in e or set(e) - {"data", "name", "set"}:
                    raise ValueError(f"{where}: expected {{data: DIR, name: NAME, set: [K=V ...]}}, got {e!r}")
                extra = e.get("set", []) or []
                if not isinstance(extra, list) or not all(isinstance(x, str) for x in extra):
                    raise ValueError(f"{where}: 'set' must be a list of 'stageN.KEY=VALUE' strings")
                data = (p.parent / str(e["data"])).resolve()
                entries.append((str(e.get("name") or data.name), data, list(extra), where))
        elif p.is_dir() and (done := batch_outputs(p, "render")) is not None:
            entries += [(d.name, d.resolve(), [], str(d)) for d in done]
        elif p.is_dir():
            entries.append((p.resolve().name, p.resolve(), [], str(p)))
        else:
            raise ValueError(f"{p}: not a dataset folder, a 'batch render' folder or a subjects file (.yaml)")
    out = []
    for name, data, extra, where in entries:
        if not data.is_dir():
            raise ValueError(f"{where}: dataset folder {data} does not exist")
        try:
            cfg = decompose_config(preset, list(sets) + extra)
        except ValueError as e:
            raise ValueError(f"{where} ({name}): {e}") from None
        # the resolved configuration is what counts: the order of --set values does not
        out.append(Subject(name, str(data), STEPS, {"data": str(data), "preset": preset, "set": list(sets) + extra},
                           {"config": dataclasses.asdict(cfg)}, (str(data),)))
    return _unique(out, "give them names in a subjects file")


def _set_path(spec: dict, key: str, value) -> None:
    node = spec
    parts = key.split(".")
    for k in parts[:-1]:
        if not isinstance(node.get(k), dict):
            node[k] = {}
        node = node[k]
    node[parts[-1]] = value


def variations(path) -> list:
    """A variation file -> [(name, spec)], every combination of its ``vary`` values, each spec validated."""
    from ..scan.layered import load_spec, validate_spec
    path = Path(path)
    d = read_yaml(path, "a mapping with 'base' (a scene spec) and 'vary' ({key: [values]})")
    if set(d) - {"base", "vary"} or "base" not in d or not isinstance(d.get("vary"), dict) or not d["vary"]:
        raise ValueError(f"{path}: expected 'base: SCENE.yaml' and 'vary: {{dotted.key: [values, ...]}}'")
    base = load_spec(path.parent / str(d["base"]))
    axes = []
    for key, vals in d["vary"].items():
        if not isinstance(vals, list) or not vals:
            raise ValueError(f"{path}: vary.{key}: expected a non-empty list of values")
        axes.append((str(key), vals))
    out = []
    for combo in itertools.product(*[range(len(v)) for _, v in axes]):
        spec = copy.deepcopy(base)
        tag = []
        for (key, vals), i in zip(axes, combo):
            _set_path(spec, key, copy.deepcopy(vals[i]))
            tag.append(f"{key.rsplit('.', 1)[-1]}{i}")
        spec["name"] = f"{base['name']}-" + "-".join(tag)
        out.append((spec["name"], validate_spec(spec, f"{path}: {spec['name']} ({dict(zip([k for k, _ in axes], combo))})")))
    return out


def _scans_in(folder: Path) -> list:
    """A collection folder: every scan file or scan folder directly inside it, or in a sub-folder of its own; and
    every frame of every 4D-DRESS take at any depth (``SUBJECT/OUTFIT/TAKE/Meshes_pkl/mesh-f*.pkl``)."""
    from ..scan.loaders import d4dress_frames, d4dress_takes_below, is_d4dress_take
    if is_d4dress_take(folder):          # its SMPL / SMPLX folders hold body-model PLYs, not scans
        return d4dress_frames(folder)
    found = []
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES:
            found.append(p)
        elif p.is_dir() and (p / "scan.json").is_file():
            found.append(p)
        elif p.is_dir() and not is_d4dress_take(p):
            inner = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in SCAN_SUFFIXES)
            if inner:
                found.append(next((q for q in inner if q.stem == p.name), inner[0]))
    for take in d4dress_takes_below(folder):
        found += d4dress_frames(take)
    return found


def _scan_inputs(p: Path) -> tuple:
    """The files a scan subject's hash covers: the scan (file or folder); for a 4D-DRESS frame every file that
    makes its scan (``D4DressFrame.files``: labels, texture atlas and the take's ``basic_info.pkl`` too)."""
    from ..scan.loaders import D4DressFrame
    if p.suffix.lower() == ".pkl":
        return tuple(str(f) for f in D4DressFrame.of(p).files())
    return (str(p.resolve()),)


def render_subjects(inputs, res: int | None, shading: str, up: str) -> list:
    from ..scan.layered import load_spec
    out = []

    def spec_subject(name, spec, where):
        settings = {"res": res, "shading": shading}
        out.append(Subject(name, where, ("dataset",), {"spec": spec, **settings}, {**settings, "spec": spec}))

    def scan_subject(p: Path):
        from ..scan.loaders import D4DressFrame
        settings = {"res": res or 256, "shading": shading, "up": up}
        name = D4DressFrame.of(p).name if p.suffix.lower() == ".pkl" else p.stem if p.is_file() else p.name
        out.append(Subject(name, str(p.resolve()), ("dataset",), {"scan": str(p.resolve()), **settings}, settings,
                           _scan_inputs(p)))

    for inp in inputs:
        p = Path(inp)
        if p.is_file() and p.suffix.lower() in (".yaml", ".yml"):
            d = read_yaml(p, "a scene spec or a variation file")
            if "vary" in d:
                for name, spec in variations(p):
                    spec_subject(name, spec, f"{p.resolve()}#{name}")
            else:
                spec = load_spec(p)
                spec_subject(spec["name"], spec, str(p.resolve()))
        elif p.is_file() and p.suffix.lower() in SCAN_SUFFIXES + (".pkl",):
            scan_subject(p)
        elif p.is_dir() and (p / "scan.json").is_file():
            scan_subject(p)
        elif p.is_dir():
            scans = _scans_in(p)
            if not scans:
                raise ValueError(f"{p}: a folder with no scans (PLY / OBJ / GLB files, or 'lgs-mi scan' folders, "
                                 f"directly inside or one level down, or 4D-DRESS takes below it)")
            for s in scans:
                scan_subject(s)
        else:
            raise ValueError(f"{p}: not a scene spec, variation file, scan file or scan folder")
    return _unique(out, "rename one (a spec's 'name', a scan's file or folder)")


def tryon_subjects(bodies, garments, poses, views: int, gifs: bool) -> list:
    from ..pipeline.repose import parse_pose
    for p in poses:
        parse_pose(p)      # a bad pose stops the batch now, not in every task
    def runs(paths):
        found = []
        for r in map(Path, paths):
            done = batch_outputs(r, "decompose") if r.is_dir() else None
            found += done if done is not None else [r]
        return found
    out = []
    for b, g in itertools.product(runs(bodies), runs(garments)):
        b, g = Path(b).resolve(), Path(g).resolve()
        for r in (b, g):
            if not (r / "layers" / "inner_canonical.ply").is_file():
                raise ValueError(f"{r}: not a decomposition run (no layers/inner_canonical.ply)")
        if b == g:
            continue
        settings = {"poses": list(poses), "views": views, "gifs": gifs}
        out.append(Subject(f"{b.name}+{g.name}", f"{b} + {g}", ("tryon",),
                           {"body": str(b), "garment": str(g), **settings}, settings,
                           (str(b / "layers"), str(g / "layers"))))
    return _unique(out, "two runs of the same name: give their batch folders or rename one")
