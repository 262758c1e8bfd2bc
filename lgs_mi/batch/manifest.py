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


def input_hash(paths) -> str:
    """sha256 over the relative paths, sizes and contents of every file of the inputs (files or folders)."""
    h = hashlib.sha256()
    for path in map(Path, paths):
        files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
        h.update(f"{path.name}\0{len(files)}\0".encode())
        for f in files:
            h.update(f"{f.relative_to(path) if f != path else f.name}\0{f.stat().st_size}\0".encode())
            with open(f, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
    return h.hexdigest()[:16]


def settings_hash(settings) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


class Manifest:
    """``subjects``: name -> {"input", "input_hash", "settings_hash", "steps": {step: record}}."""

    def __init__(self, path: Path, kind: str):
        self.path = Path(path)
        self.kind = kind
        self.subjects: dict = {}
        if self.path.is_file():
            d = json.loads(self.path.read_text())
            if d.get("kind") != kind:
                raise ValueError(f"{self.path}: a batch of kind {d.get('kind')!r}, not {kind!r}; choose another -o")
            self.subjects = d.get("subjects", {})

    def register(self, name: str, source: str, digest: str, settings: str, steps) -> list:
        """Record a subject of this call; the steps still to run (all of them when its input or settings changed)."""
        old = self.subjects.get(name)
        same = old is not None and old.get("input_hash") == digest and old.get("settings_hash") == settings
        recs = old["steps"] if same else {}
        self.subjects[name] = {"input": source, "input_hash": digest, "settings_hash": settings,
                               "steps": {s: recs.get(s, {"state": "pending", "attempts": 0}) for s in steps}}
        if old is not None and not same:
            self.subjects[name]["note"] = "input or settings changed since the last call: every step runs again"
        return [s for s in steps if self.subjects[name]["steps"][s]["state"] != "done"]

    def step(self, name: str, step: str) -> dict:
        return self.subjects[name]["steps"][step]

    def update(self, name: str, step: str, **fields) -> None:
        rec = self.step(name, step)
        rec.update(fields)
        rec["at"] = time.strftime("%Y-%m-%d %H:%M:%S")
        self.save()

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
