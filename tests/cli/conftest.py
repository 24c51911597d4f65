"""Running `evfleet` in process: `services.cli.main` exactly as the console entry point runs it."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from services.cli import main


@dataclass
class Outcome:
    code: int
    out: str
    err: str

    @property
    def err_lines(self) -> list[str]:
        return [line for line in self.err.splitlines() if line.strip()]


@pytest.fixture
def cli(capsys):
    """`cli("simulate", "--days", "1")` → the exit code and what went to stdout and stderr."""

    def run(*args: str) -> Outcome:
        with pytest.raises(SystemExit) as exc:
            main([str(a) for a in args])
        cap = capsys.readouterr()
        code = exc.value.code
        return Outcome(code if isinstance(code, int) else (0 if code is None else 1), cap.out, cap.err)

    return run
