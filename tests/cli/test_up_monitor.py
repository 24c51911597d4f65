"""`evfleet up` on the bus, live (issue 10, 3.3 and 3.8): the monitor line it prints watches that very
run, and its bar follows the simulator's ticks. Real processes and a paced day: slow."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from common.model.config import Config
from tests.cli.test_rough_edges import _Bar

pytestmark = pytest.mark.slow

SMALL = ("--case", "load", "--policy", "greedy", "--days", "1", "--evs", "8")
# A simulated day in about 6 s of wall time: long enough to watch, short enough for the suite.
SPEED = str(86400 / 6)


def test_the_monitor_line_up_prints_receives_its_telemetry(tmp_path) -> None:
    up = subprocess.Popen([sys.executable, "-m", "services", "up", *SMALL, "--speed", SPEED, "--out",
                           str(tmp_path / "up")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = up.stderr.readline().strip()
        prefix = "watch it live: evfleet monitor "
        assert first.startswith(prefix), first
        argv = first.removeprefix("watch it live: evfleet ").split()
        mon = subprocess.run([sys.executable, "-m", "services", *argv, "--count", "3", "--timeout", "30"],
                             capture_output=True, text=True, timeout=120)
        _, stderr = up.communicate(timeout=180)
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
    assert up.returncode == 0, stderr
    assert mon.returncode == 0, mon.stderr
    lines = mon.stdout.strip().splitlines()
    assert len(lines) == 3 and all(" fleet " in line and "greedy" in line for line in lines), mon.stdout
    assert mon.stderr.splitlines()[-1] == "monitor: 3 telemetry messages"


def test_the_up_bar_counts_the_simulated_steps(tmp_path, monkeypatch, cli) -> None:
    bars: list[_Bar] = []

    def make() -> _Bar:
        bars.append(_Bar())
        return bars[-1]

    monkeypatch.setattr("services.cli.up_cmd.progress", make)
    t0 = time.monotonic()
    r = cli("up", *SMALL, "--speed", SPEED, "--out", tmp_path / "up")
    assert r.code == 0, r.err
    task = bars[0].tasks[0]
    total = Config().time.steps_per_day
    assert task["total"] == total
    done = task["completed"]
    assert done == sorted(done) and done[-1] == total
    # Polled while the day ran: the bar moved through the day, not only at the end.
    assert len({d for d in done if 0 < d < total}) >= 5, (done, time.monotonic() - t0)
