"""Output folders: lgs-mi replaces only what it wrote itself.

Every folder a command writes as a whole (a dataset, a capture, photos, a scan export) carries a marker file,
``.lgs-mi.json`` (``{"kind": ...}``), and is built in ``OUT.partial`` (marked too) and renamed into place at the
end, so an interrupted command never leaves a half-written ``OUT``. Before any long work, :func:`check_target`
decides whether ``OUT`` may be written:

- absent, or an empty folder: yes;
- a folder lgs-mi wrote as the same kind: replaced when it holds the same thing (the same spec and rig) or with
  ``--force``; otherwise refused, naming ``--force``;
- anything else — a file, a folder of another kind, a folder holding files lgs-mi did not write — is refused,
  ``--force`` or not, and nothing in it is touched.

Folders written before the marker existed are recognised by their own files (``dataset.json`` of a dataset or a
capture, ``decompose.json`` of a decomposition, a demo's ``summary.json`` beside its dataset). Run folders (``train``, ``decompose``) are never replaced: they refuse a second run and continue one
with ``--resume``; :func:`require_folder` gives them the same clear error when ``-o`` names a file.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

MARKER = ".lgs-mi.json"


def mark(folder: Path, kind: str) -> None:
    """Mark ``folder`` (created if needed) as written by lgs-mi as ``kind``."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / MARKER).write_text(json.dumps({"kind": kind, "written_by": "lgs-mi"}))


def kind_of(folder: Path) -> str | None:
    """The kind lgs-mi wrote ``folder`` as, or None when lgs-mi did not write it."""
    m = folder / MARKER
    if m.is_file():
        try:
            return str(json.loads(m.read_text())["kind"])
        except (ValueError, KeyError, TypeError):
            return None
    meta = folder / "dataset.json"          # written before the marker existed
    if meta.is_file():
        try:
            d = json.loads(meta.read_text())
        except ValueError:
            return None
        if isinstance(d, dict) and "format" in d and "hash" in d:
            return "capture" if d.get("kind") == "capture" else "dataset"
    if (folder / "decompose.json").is_file():
        return "decomposition"
    if (folder / "summary.json").is_file() and (folder / "dataset" / "dataset.json").is_file():
        return "demo"
    return None


def require_folder(out: Path, what: str = "-o") -> None:
    """A clear error when ``out`` exists and is not a folder."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: is a file; {what} names the folder to write, not a file")


def check_target(out: Path, kind: str, force: bool, same: bool = False) -> None:
    """Refuse, before any work, to write ``kind`` into ``out`` unless the rules above allow it. ``same``: ``out``
    already holds this very output (then it is rewritten without ``--force``)."""
    require_folder(out)
    if not out.exists() or not any(out.iterdir()):
        return
    have = kind_of(out)
    if have == kind:
        if same or force:
            return
        raise ValueError(f"{out}: holds a different lgs-mi {kind}; use --force to replace it, or choose another "
                         f"folder")
    if have is not None:
        raise ValueError(f"{out}: holds an lgs-mi {have}, not a {kind}; choose another folder (--force replaces "
                         f"only a {kind})")
    entries = sorted(p.name for p in out.iterdir())
    raise ValueError(f"{out}: exists and holds files lgs-mi did not write ({len(entries)} entries, e.g. "
                     f"{entries[0]!r}); lgs-mi never deletes them, --force or not: choose another folder")


def staging(out: Path, kind: str) -> Path:
    """A fresh, marked ``OUT.partial`` to build ``out`` in; a leftover one is removed only if lgs-mi made it."""
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        if not tmp.is_dir() or kind_of(tmp) != kind:
            raise ValueError(f"{tmp}: exists and is not an unfinished lgs-mi {kind} (lgs-mi builds {out.name} "
                             f"there); move it away or choose another output folder")
        shutil.rmtree(tmp)
    mark(tmp, kind)
    return tmp


def commit(tmp: Path, out: Path, kind: str) -> None:
    """Put the finished ``tmp`` in place of ``out`` (which :func:`check_target` allowed)."""
    if out.exists():
        if any(out.iterdir()) and kind_of(out) != kind:    # changed since the check: never delete it
            raise ValueError(f"{out}: changed while lgs-mi was writing; the result is in {tmp}")
        shutil.rmtree(out)
    tmp.rename(out)


def remove_own(folder: Path, kind: str) -> None:
    """Remove ``folder`` if it is an lgs-mi ``kind`` (a demo's own earlier output); refuse anything else."""
    if not folder.exists():
        return
    check_target(folder, kind, force=True)
    shutil.rmtree(folder)
