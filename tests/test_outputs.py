"""Output folders: lgs-mi replaces only what it wrote itself (``lgs_mi.outputs``)."""
import hashlib
import json
from pathlib import Path

import pytest

from lgs_mi import outputs
from lgs_mi.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _tree(folder: Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _user_folder(tmp_path) -> Path:
    d = tmp_path / "mine"
    (d / "sub").mkdir(parents=True)
    (d / "thesis.tex").write_text("years of work")
    (d / "sub" / "data.csv").write_text("1,2,3")
    return d


@pytest.mark.parametrize("argv", [
    ["dataset", str(ROOT / "scenes/tiny.yaml"), "-o", "{out}", "--force"],
    ["dataset", str(ROOT / "scenes/tiny.yaml"), "-o", "{out}"],
    ["scan", str(ROOT / "scenes/tiny.yaml"), "-o", "{out}", "--force"],
    ["photos", "{data}", "-o", "{out}", "--force"],
    ["demo", "-o", "{out}", "--quick"],
])
def test_force_never_deletes_a_folder_lgs_mi_did_not_write(argv, tmp_path, capsys, tiny_dataset):
    d = _user_folder(tmp_path)
    before = _tree(d)
    rc = main([a.format(out=d, data=tiny_dataset) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2 and "lgs-mi did not write" in err and str(d) in err, err
    assert _tree(d) == before


def test_output_rules(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    with pytest.raises(ValueError, match="is a file"):
        outputs.check_target(f, "dataset", force=True)
    outputs.check_target(tmp_path / "absent", "dataset", force=False)
    (tmp_path / "empty").mkdir()
    outputs.check_target(tmp_path / "empty", "dataset", force=False)
    ds = tmp_path / "ds"
    outputs.mark(ds, "dataset")
    (ds / "x.png").write_bytes(b"1")
    with pytest.raises(ValueError, match="different lgs-mi dataset; use --force"):
        outputs.check_target(ds, "dataset", force=False)
    outputs.check_target(ds, "dataset", force=True)
    outputs.check_target(ds, "dataset", force=False, same=True)
    with pytest.raises(ValueError, match="holds an lgs-mi dataset, not a capture"):
        outputs.check_target(ds, "capture", force=True)
    # a leftover OUT.partial is removed only if lgs-mi made it
    mine = tmp_path / "out.partial"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not an unfinished lgs-mi dataset"):
        outputs.staging(tmp_path / "out", "dataset")
    assert (mine / "notes.txt").read_text() == "mine"
    outputs.mark(tmp_path / "other.partial", "dataset")
    tmp = outputs.staging(tmp_path / "other", "dataset")
    (tmp / "done").write_text("1")
    outputs.commit(tmp, tmp_path / "other", "dataset")
    assert (tmp_path / "other" / "done").is_file() and outputs.kind_of(tmp_path / "other") == "dataset"
    # a file the user put into an lgs-mi folder makes --force refuse it; the swap never leaves no folder
    outputs.check_target(tmp_path / "other", "dataset", force=True)
    (tmp_path / "other" / "my_notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="entries lgs-mi did not write .*my_notes.txt"):
        outputs.check_target(tmp_path / "other", "dataset", force=True)
    (tmp_path / "other" / "my_notes.txt").unlink()
    tmp = outputs.staging(tmp_path / "other", "dataset")
    (tmp / "second").write_text("2")
    outputs.commit(tmp, tmp_path / "other", "dataset")
    assert sorted(p.name for p in (tmp_path / "other").iterdir()) == [outputs.MARKER, "second"]
    assert not (tmp_path / "other.old").exists() and not (tmp_path / "other.partial").exists()
    # the demo clears only its own earlier outputs
    user = _user_folder(tmp_path / "u")
    with pytest.raises(ValueError, match="lgs-mi did not write"):
        outputs.remove_own(user, "decomposition")
    assert (user / "thesis.tex").is_file()


def test_an_old_dataset_without_the_marker_is_still_recognised(tiny_dataset, tmp_path):
    assert outputs.kind_of(tiny_dataset) == "dataset"
    d = tmp_path / "old"
    d.mkdir()
    (d / "dataset.json").write_text(json.dumps({"format": 1, "hash": "abc"}))
    assert outputs.kind_of(d) == "dataset"
    (d / "dataset.json").write_text(json.dumps({"format": 1, "hash": "abc", "kind": "capture"}))
    assert outputs.kind_of(d) == "capture"


def test_a_run_folder_that_is_a_file_is_named(tiny_dataset, tmp_path, capsys):
    f = tmp_path / "run"
    f.write_text("x")
    assert main(["train", "stage1", "--data", str(tiny_dataset), "-o", str(f), "--preset", "quick"]) == 2
    assert "is a file" in capsys.readouterr().err
    assert main(["decompose", str(tiny_dataset), "-o", str(f), "--preset", "quick"]) == 2
    assert "is a file" in capsys.readouterr().err
