"""Running `evfleet` in process: `services.cli.main` exactly as the console entry point runs it."""

from __future__ import annotations

import signal
from dataclasses import dataclass

import pytest

from services.cli import main
from services.stopping import STOP_SIGNALS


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
        kept = {s: signal.getsignal(s) for s in STOP_SIGNALS}  # a service takes them over
        try:
            with pytest.raises(SystemExit) as exc:
                main([str(a) for a in args])
        finally:
            for s, handler in kept.items():
                signal.signal(s, handler)
        cap = capsys.readouterr()
        code = exc.value.code
        return Outcome(code if isinstance(code, int) else (0 if code is None else 1), cap.out, cap.err)

    return run
