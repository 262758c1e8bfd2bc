"""The repository stands alone: nothing the product, its tests or its docs read lies outside it."""
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUTSIDE = re.compile(r"\.\./shared|shared/DESIGN|reference/(official_code_recipe|mitsuba_drjit_findings|"
                     r"colmap_findings|anny_body_model|layergs_paper)")


def test_no_tracked_file_points_outside_the_repository():
    try:
        files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                               check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):   # not a git checkout: every file but the environment's
        files = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*") if p.is_file()
                 and not {".venv", ".git", ".cache", "runs"} & set(p.relative_to(ROOT).parts)]
    bad = []
    for f in files:
        p = ROOT / f
        if p.suffix not in (".py", ".md", ".yaml", ".yml", ".toml", ".txt", ".cfg", ".sh", "") or not p.is_file():
            continue
        if p.name == "test_repository.py":
            continue
        text = p.read_text(errors="ignore")
        bad += [f"{f}: {m.group(0)}" for m in OUTSIDE.finditer(text)]
    assert not bad, bad


def test_docs_the_code_cites_exist():
    cited = set()
    for p in list((ROOT / "lgs_mi").rglob("*.py")) + [ROOT / "README.md"]:
        cited |= set(re.findall(r"docs/[a-z_]+\.md", p.read_text()))
    assert cited and all((ROOT / c).is_file() for c in cited), sorted(cited)
