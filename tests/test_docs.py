"""The docs stay in step: every repository path a file cites exists, and CI runs exactly the README's test command."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# A path into the repository, as the docs, docstrings and comments cite one: `common/wire/bus.py`, `docs/ocpp.md`.
CITED = re.compile(r"(?<![\w/.-])((?:docs|tests|common|services|benchmarks|tools|examples|deploy)/[\w./-]*\w)(\*?)")
NOT_TEXT = (".csv", ".gz", ".epw", ".png", ".npz", ".zip")


def tracked() -> list[Path]:
    """The repository's text files (git's: tracked, or new and not ignored)."""
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout.split()
    return [ROOT / f for f in out if not f.endswith(NOT_TEXT) and not f.startswith(".venv") and (ROOT / f).is_file()]


def broken_citations(files: list[Path]) -> list[str]:
    """"file: path" for every cited repository path that does not exist (globs and ignored outputs left out)."""
    ignored = {line.strip().strip("/") for line in (ROOT / ".gitignore").read_text().splitlines() if line.strip()}
    bad = []
    for f in files:
        text = f.read_text(encoding="utf-8", errors="replace")
        for m in CITED.finditer(text):
            ref, glob = m.group(1), m.group(2)
            if glob or "<" in ref or ref in ignored or (ROOT / ref).exists():
                continue
            bad.append(f"{f.name if not f.is_relative_to(ROOT) else f.relative_to(ROOT)}: {ref}")
    return sorted(set(bad))


def test_every_cited_path_exists() -> None:
    assert broken_citations(tracked()) == []


def test_the_check_finds_a_stale_path(tmp_path) -> None:
    note = tmp_path / "note.md"
    stale = "common/" + "bus.py"  # (spelt apart: this file is checked too)
    note.write_text(f"See {stale} and common/wire/bus.py, tests/services/test_security*.py.\n")
    assert [b.rsplit(": ", 1)[1] for b in broken_citations([note])] == [stale]


def test_the_old_design_file_is_cited_nowhere() -> None:
    old = "DESIGN" + ".md"  # docs/design.md now
    assert [str(f.relative_to(ROOT)) for f in tracked() if old in f.read_text(errors="replace")] == []


def test_ci_runs_exactly_the_readmes_test_command() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    command = re.search(r"Run the tests\..*?```bash\n(.+?)\n```", readme, re.S).group(1).strip()
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert command == ".venv/bin/python -m pytest"
    assert ci.count(command) >= 1 and ci[-1] == command  # every install CI makes ends in it
