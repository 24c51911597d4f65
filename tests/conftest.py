from __future__ import annotations

import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from common.control.observation import FleetView
from common.model.config import Config
from common.model.station_report import Report


@pytest.fixture
def config() -> Config:
    return Config(seed=7)


def make_view(rows: list[dict]) -> FleetView:
    """A FleetView from hand-written EV reports (missing keys: unplugged, zero energies)."""
    n = len(rows)
    view = FleetView(n)

    def col(key: str, default: float) -> np.ndarray:
        return np.array([r.get(key, default) for r in rows], dtype=float)

    plugged = np.array([r.get("plugged", True) for r in rows], dtype=bool)
    # Unplugged rows carry their last reported energies, as the aggregator would hold them.
    view.apply(Report(np.ones(n, bool), col("departure", 0), col("needed", 0), col("to_full", 0),
                      col("power", 5.0), np.full(n, np.nan)))
    view.plugged[:] = plugged
    return view


def start_service(*args: str, log: Path) -> subprocess.Popen:
    """`python -m services ARGS` as a real process of its own (kill -9 tests), output into `log`."""
    return subprocess.Popen([sys.executable, "-m", "services", *args], stdin=subprocess.DEVNULL,
                            stdout=log.open("w"), stderr=subprocess.STDOUT, start_new_session=True)


def kill_all(procs: list[subprocess.Popen]) -> None:
    for p in reversed(procs):
        if p.poll() is None:
            p.kill()
            p.wait()


def plain_session(endpoint: str):
    """A zenoh client session with none of evfleet's code: what a third-party gateway would open."""
    import json

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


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
    """`cli("simulate", "--days", "1")` → the exit code and what went to stdout and stderr: `services.cli.main` in
    process, exactly as the console entry point runs it (without an interpreter's start and its imports)."""
    from services.cli import main
    from services.stopping import STOP_SIGNALS

    def run(*args: object) -> Outcome:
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


def pytest_collection_modifyitems(config, items) -> None:
    """The files with a slow test first, then those with a hypothesis test (seconds each), then the paced ones, then
    the rest, each file's tests kept together and in order: under `--dist loadfile` the last files handed out set how
    long one worker runs on alone, and a quick file's tail is a short one. A `paced` file (its services run at
    thousands of times the wall's pace, so a loaded machine changes the days it records) runs beside quick files,
    not beside another end-to-end run: started first, the three-day autonomy test's candidates all lost to greedy."""
    rank: dict[Path, int] = {}
    for item in items:
        if item.get_closest_marker("paced"):
            heavy = 2
        elif item.get_closest_marker("slow"):
            heavy = 0
        else:
            heavy = 1 if getattr(item.obj, "is_hypothesis_test", False) else 3
        rank[item.path] = min(rank.get(item.path, 3), heavy)
    items.sort(key=lambda item: rank[item.path])
