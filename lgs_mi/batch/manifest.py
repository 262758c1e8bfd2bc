"""The batch folder's manifest (``DIR/manifest.json``): per subject its input, the input's hash and settings, and
per step its state, attempts, seconds, metrics and error. Only the driver writes it (atomically: a temporary
file renamed over it), after every change, so a killed driver loses nothing but the steps then running.

States: ``pending`` (not run yet), ``running``, ``done``, ``failed`` (the error says why), ``skipped`` (an earlier
step of the subject failed in this call).
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

FORMAT = 1


def _files(paths) -> list:
    """(input root, file) for every file of the inputs (files or folders), sorted within each root."""
    out = []
    for path in map(Path, paths):
        files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
        out += [(path, f) for f in files]
    return out


def input_stat(files) -> str:
    """A fingerprint of the files' names, sizes and modification times (cheap: no file is read); ``files`` as
    ``_files`` lists them."""
    h = hashlib.sha256()
    for root, f in files:
        st = f.stat()
        h.update(f"{root}\0{f}\0{st.st_size}\0{st.st_mtime_ns}\0".encode())
    return h.hexdigest()[:16]


def input_hash(files) -> str:
    """sha256 over the relative paths, sizes and contents of the files (``_files``)."""
    h = hashlib.sha256()
    for root, f in files:
        h.update(f"{root.name}\0{f.relative_to(root) if f != root else f.name}\0{f.stat().st_size}\0".encode())
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()[:16]


def read_manifest(path: Path) -> dict:
    """A batch folder's manifest as a dict; a damaged file is an error naming it."""
    try:
        return json.loads(Path(path).read_text())
    except ValueError as e:
        raise ValueError(f"{path}: not a readable batch manifest ({e}); it is that batch's record: restore it or "
                         f"choose another batch folder") from None


def settings_hash(settings) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


class Manifest:
    """``subjects``: name -> {"input", "input_hash", "settings_hash", "steps": {step: record}}."""

    def __init__(self, path: Path, kind: str):
        self.path = Path(path)
        self.kind = kind
        self.subjects: dict = {}
        if self.path.is_file():
            d = read_manifest(self.path)
            if d.get("kind") != kind:
                raise ValueError(f"{self.path}: a batch of kind {d.get('kind')!r}, not {kind!r}; choose another -o")
            self.subjects = d.get("subjects", {})

    def content_hash(self, name: str, paths) -> tuple:
        """(input hash, stat fingerprint) of a subject's inputs; the files are read again only when a name, size or
        time changed since the last call (``input_stat``)."""
        files = _files(paths)
        stat = input_stat(files)
        old = self.subjects.get(name, {})
        same = old.get("input_stat") == stat and "input_hash" in old
        return (old["input_hash"] if same else input_hash(files)), stat

    def register(self, name: str, source: str, digest: tuple, settings: str, steps, done_on_disk) -> tuple:
        """Record a subject of this call: (the steps still to run, whether its earlier output is stale). A step is
        still to run unless its record is ``done`` and ``done_on_disk(step)`` agrees; all of them when the
        subject's input or settings changed since the last call."""
        (digest, stat), old = digest, self.subjects.get(name)
        same = old is not None and old.get("input_hash") == digest and old.get("settings_hash") == settings
        recs = old["steps"] if same else {}
        steps_now, redo = {}, False
        for st in steps:       # once a step runs again, every later one does (it reads that step's output)
            r = dict(recs.get(st, {"state": "pending", "attempts": 0}))
            if r["state"] == "done" and (redo or not done_on_disk(st)):
                r.update(state="pending", note="recorded done, but its output is missing or an earlier step runs "
                                               "again: runs again")
            redo = redo or r["state"] != "done"
            steps_now[st] = r
        self.subjects[name] = {"input": source, "input_hash": digest, "input_stat": stat, "settings_hash": settings,
                               "steps": steps_now}
        if old is not None and not same:
            self.subjects[name]["note"] = "input or settings changed since the last call: every step runs again"
        return [s for s in steps if steps_now[s]["state"] != "done"], old is not None and not same

    def step(self, name: str, step: str) -> dict:
        return self.subjects[name]["steps"][step]

    def update(self, name: str, step: str, **fields) -> None:
        """Change a step's record (``save`` writes it out)."""
        rec = self.step(name, step)
        rec.update(fields)
        rec["at"] = time.strftime("%Y-%m-%d %H:%M:%S")

    def save(self) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text(json.dumps({"format": FORMAT, "kind": self.kind, "subjects": self.subjects}, indent=1,
                                  default=str))
        os.replace(tmp, self.path)

    def state(self, name: str) -> str:
        """A subject's state: done when every step is; else its first failed, running or pending step."""
        steps = self.subjects[name]["steps"]
        for want in ("failed", "skipped", "running", "pending"):
            hit = [s for s, r in steps.items() if r["state"] == want]
            if hit:
                return f"{want} ({hit[0]})" if want != "skipped" else f"failed ({hit[0]} skipped)"
        return "done"
