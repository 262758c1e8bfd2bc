"""Mutation testing (validation/mutants.py): every planted bug is caught, the renderer's by ≥ 3× a tolerance.

The full run takes several minutes on two cores (one child process per mutant); it is part of the README test
command, so CI runs it on every change.
"""
from pathlib import Path

import pytest

from lgs_mi_validation import mutants


def test_every_mutant_applies_to_exactly_one_place(tmp_path):
    kinds = {m.kind for m in mutants.MUTANTS}
    assert len(mutants.MUTANTS) >= 25 and {"shared", "gradient", "camera", "stats", "training", "piece"} <= kinds
    assert sum(m.kind == "shared" for m in mutants.MUTANTS) >= 4 and sum(m.kind == "gradient" for m in mutants.MUTANTS) >= 2
    for m in mutants.MUTANTS:
        src = (mutants.PKG / m.file).read_text()
        assert src.count(m.old) == 1, m.name
        for t in m.tests:
            assert (mutants.PKG.parent / t.split("::")[0]).is_file(), t
    with pytest.raises(ValueError, match="occurs 0 times"):
        mutants.apply(mutants.Mutant("stale", "forward", "render/options.py", "no such text", "x"), tmp_path)


def test_the_cross_checks_catch_every_planted_bug():
    s = mutants.run_mutants(jobs=2, progress=None)
    table = mutants.format_table(s)
    print(table)
    assert s["pass"], table
    for r in s["mutants"]:
        if r["check"] not in ("pytest", "mitsuba"):
            assert r["margin"] >= mutants.MARGIN, r
