"""Output folders: lgs-mi replaces only what it wrote itself.

Every folder a command writes as a whole (a dataset, a capture, photos, a scan export) carries a marker file,
``.lgs-mi.json`` (``{"kind": ...}``), and is built in ``OUT.partial`` (marked too) and renamed into place at the
end, so an interrupted command never leaves a half-written ``OUT``. Before any long work, :func:`check_target`
decides whether ``OUT`` may be written:

- absent, or an empty folder: yes;
- a folder lgs-mi wrote as the same kind: replaced when it holds the same thing (the same spec and rig) or with
  ``--force``; otherwise refused, naming ``--force``. The marker lists the entries lgs-mi wrote, so a folder
  into which the user put files of their own is refused too;
- anything else — a file, a folder of another kind, a folder holding files lgs-mi did not write — is refused,
  ``--force`` or not, and nothing in it is touched.

Folders written before the marker existed are recognised by their own files (``dataset.json`` of a dataset or a
capture, ``decompose.json`` of a decomposition, a demo's ``summary.json`` beside its dataset, ``gt_transforms.json``
of photos, ``sfm.json`` of a ``colmap sfm`` folder, ``scan.json`` of a scan export). Run folders (``train``, ``decompose``) are never replaced: they refuse a second run and continue one
with ``--resume``; :func:`require_folder` gives them the same clear error when ``-o`` names a file.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

MARKER = ".lgs-mi.json"


def mark(folder: Path, kind: str, entries: list | None = None) -> None:
    """Mark ``folder`` (created if needed) as written by lgs-mi as ``kind``; ``entries``: its top-level names."""
    folder.mkdir(parents=True, exist_ok=True)
    d = {"kind": kind, "written_by": "lgs-mi"}
    if entries is not None:
        d["entries"] = sorted(entries)
    (folder / MARKER).write_text(json.dumps(d))


def _marker(folder: Path) -> dict | None:
    try:
        d = json.loads((folder / MARKER).read_text())
        return d if isinstance(d, dict) and isinstance(d.get("kind"), str) else None
    except (OSError, ValueError):
        return None


def kind_of(folder: Path) -> str | None:
    """The kind lgs-mi wrote ``folder`` as, or None when lgs-mi did not write it."""
    m = folder / MARKER
    if m.is_file():
        d = _marker(folder)
        return d["kind"] if d else None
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
    if (folder / "gt_transforms.json").is_file() and (folder / "images").is_dir() and (folder / "masks").is_dir():
        return "photos"
    if (folder / "sfm.json").is_file() and (folder / "sparse").is_dir():
        return "sfm"
    if (folder / "scan.json").is_file() and (folder / "scan.ply").is_file():
        return "scan"
    return None


def _foreign_entries(folder: Path) -> list:
    """Top-level entries of an lgs-mi folder that lgs-mi did not put there (its marker lists what it wrote)."""
    d = _marker(folder)
    if not d or "entries" not in d:
        return []
    return sorted(set(p.name for p in folder.iterdir()) - set(d["entries"]) - {MARKER})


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
        extra = _foreign_entries(out)
        if extra:
            raise ValueError(f"{out}: an lgs-mi {kind}, but it also holds {len(extra)} entries lgs-mi did not write "
                             f"(e.g. {extra[0]!r}); lgs-mi never deletes them: move them away or choose another "
                             f"folder")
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
    """Put the finished ``tmp`` in place of ``out`` (which :func:`check_target` allowed): the old ``out`` is renamed
    aside first and removed only once the new one is in place, so an interruption never leaves no ``out``."""
    mark(tmp, kind, [p.name for p in tmp.iterdir() if p.name != MARKER])
    old = None
    if out.exists():
        if any(out.iterdir()) and (kind_of(out) != kind or _foreign_entries(out)):   # changed since the check
            raise ValueError(f"{out}: changed while lgs-mi was writing; the result is in {tmp}")
        old = out.with_name(out.name + ".old")
        if old.exists():
            if kind_of(old) != kind:
                raise ValueError(f"{old}: exists and is not an lgs-mi {kind}; the result is in {tmp}")
            shutil.rmtree(old)
        out.rename(old)
    tmp.rename(out)
    if old is not None:
        shutil.rmtree(old)


def remove_own(folder: Path, kind: str) -> None:
    """Remove ``folder`` if it is an lgs-mi ``kind`` (a demo's own earlier output); refuse anything else."""
    if not folder.exists():
        return
    check_target(folder, kind, force=True)
    shutil.rmtree(folder)
