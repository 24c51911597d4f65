"""`evfleet up --sessions FILE --speed 0` equals `evfleet simulate --sessions FILE` byte for byte (docs/design.md
§9.6): the replay through the simulated stations, with real early leavers, overstays and misses measured by the
aggregator from the statuses.

`simulate` runs in process (the CLI's own code, without an interpreter's start and imports); `up` as a process."""

from __future__ import annotations

import json
import subprocess
import sys
from datetime import datetime

import pytest

from tests.services.site_harness import (
    produced_sessions,
    recorded_drivers,
    recorded_outcomes,
    recorded_sessions,
    same_sessions,
)
from tests.sessions_data import LA, generate, with_users, write_csv, write_json

pytestmark = pytest.mark.slow


def _evfleet(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services", *args], capture_output=True, text=True, timeout=240)


# One day holds what is checked (15 sessions: 10 drivers leave early, 5 overstay); one case replays two, across a
# midnight.
@pytest.mark.parametrize("case, fmt, stations, days", [("load", "csv", "sim", 2), ("pv", "json", "sim", 1),
                                                        ("ramp", "csv", "ocpp", 1)])
def test_up_equals_simulate_on_a_replay(case, fmt, stations, days, tmp_path, cli):
    sessions = with_users(generate(start=datetime(2020, 5, 4, tzinfo=LA), days=days, stations=8, seed=11))
    path = (write_csv(tmp_path / "s.csv.gz", sessions) if fmt == "csv"
            else write_json(tmp_path / "s.json", sessions))
    sim, up = tmp_path / "sim", tmp_path / "up"
    args = ["--case", case, "--policy", "greedy", "--sessions", str(path), "--seed", "2"]
    a = cli("simulate", *args, "--out", sim)
    assert a.code == 0, a.err + a.out
    b = _evfleet("up", *args, "--speed", "0", "--stations", stations, "--out", str(up))
    assert b.returncode == 0, b.stderr + b.stdout
    assert "real drivers" in b.stdout
    for name in ("trace.csv", "summary.json", "sessions.csv", "sessions.json"):
        assert (up / name).read_text() == (sim / name).read_text(), name
    summary = json.loads((up / "summary.json").read_text())
    block = summary["sessions"]
    # The run has what makes real drivers differ from the commute: early leavers and overstays.
    assert block["drivers_left_early"] > 0 and block["overstays"] > 0 and block["sessions"] > 10
    assert summary["total"]["departures"] == block["sessions"]
    # The aggregator's own history of the run: the stays the stations produced (issue 23).
    same_sessions(recorded_sessions(up / "site.sqlite"), produced_sessions(up / "sessions.csv"), stations == "sim")
    _same_drivers(up, sessions)
    # What the aggregator judged of each stay from the statuses alone is what the stations' sessions say.
    outcomes = recorded_outcomes(up / "site.sqlite")
    assert outcomes["left_early"][0] == block["left_early"] > 0
    assert outcomes["left_early"][1] == pytest.approx(block["left_early_kwh"], abs=1e-6)
    assert outcomes.get("served", (0, 0.0))[0] == block["served"]
    assert sum(kwh for _, kwh in outcomes.values()) == pytest.approx(block["shortfall_kwh"], abs=1e-6)


def _same_drivers(up, sessions) -> None:
    """The history knows each stay's driver as the file names it: the replay's user ids came over the bus."""
    recorded = recorded_drivers(up / "site.sqlite")
    assert any(d is not None for _, d in recorded) and any(d is None for _, d in recorded)
    # A stay begins at the step nearest its arrival; one back to back with the stay before, a step later.
    for t, driver in recorded:
        users = {g.user for g in sessions if -300 <= t - g.arrival.timestamp() <= 900}
        assert users and driver in users, (t, driver, users)


def test_up_equals_simulate_on_the_bundled_caltech_file(tmp_path, cli):
    """On a fresh clone: the bundled ACN sessions through the services, a pre-lockdown weekday (71 sessions)."""
    from common.model.bundled import CALTECH_SESSIONS

    sim, up = tmp_path / "sim", tmp_path / "up"
    args = ["--case", "load", "--policy", "greedy", "--sessions", str(CALTECH_SESSIONS), "--start", "2020-03-02",
            "--days", "1"]
    a = cli("simulate", *args, "--out", sim)
    assert a.code == 0, a.err + a.out
    b = _evfleet("up", *args, "--speed", "0", "--out", str(up))
    assert b.returncode == 0, b.stderr + b.stdout
    for name in ("trace.csv", "summary.json", "sessions.csv"):
        assert (up / name).read_text() == (sim / name).read_text(), name
    assert json.loads((up / "summary.json").read_text())["sessions"]["sessions"] > 20


def test_up_equals_simulate_with_the_driver_model(tmp_path, cli):
    """The aggregator plans with the same driver model as the simulator (`up` fits it once and hands it over)."""
    from tests.drivers_data import habits

    path = write_csv(tmp_path / "h.csv.gz", with_users(habits(days=16)))
    cfg = tmp_path / "small.toml"
    cfg.write_text("[drivers]\nmax_iter = 20\n")
    sim, up, plain = tmp_path / "sim", tmp_path / "up", tmp_path / "plain"
    args = ["--case", "load", "--policy", "greedy", "--sessions", str(path), "--start", "2020-05-18", "--days", "2",
            "--config", str(cfg)]
    a = cli("simulate", *args, "--drivers", "fit", "--out", sim)
    assert a.code == 0, a.err + a.out
    b = _evfleet("up", *args, "--drivers", "fit", "--speed", "0", "--out", str(up))
    assert b.returncode == 0, b.stderr + b.stdout
    for name in ("trace.csv", "summary.json", "sessions.csv"):
        assert (up / name).read_text() == (sim / name).read_text(), name
    assert (up / "drivers.npz").is_file()
    _same_drivers(up, with_users(habits(days=16)))
    c = cli("simulate", *args, "--out", plain)
    assert c.code == 0, c.err + c.out
    assert (plain / "trace.csv").read_text() != (sim / "trace.csv").read_text()  # it did plan otherwise
