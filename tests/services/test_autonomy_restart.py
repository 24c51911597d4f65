"""Issue 23 end to end, the restart: kill -9 of `aggregator --live --learn` mid-day (the setting of
`tests/services/test_autonomy.py`): the history loses at most the step in flight, learning resumes, and the model that
was driving drives again. A file of its own so that the suite's workers run it beside the three-day test."""

from __future__ import annotations

import os
import signal
import sqlite3
import time
from datetime import datetime

import pytest

from tests.conftest import start_service
from tests.services.site_harness import produced_sessions
from tests.services.test_autonomy import SETTLE, START, _bus, _evfleet, _nights, _site

pytestmark = [pytest.mark.slow, pytest.mark.paced]


def test_kill_9_mid_day_and_restart(tmp_path):
    db_path = tmp_path / "agg" / "site.sqlite"
    with _bus(tmp_path) as (ep, procs, tel):
        origin = time.time() + 8.0
        site = _site(ep, origin, tmp_path)
        agg_args = ["aggregator", "--live", "--learn", "--case", "load", "--out", tmp_path / "agg", "--trees", "10",
                    "--iterations", "10", *SETTLE, *site]
        first = start_service(*agg_args, log=tmp_path / "agg1.log")
        procs.append(first)
        sim = start_service("charger-sim", "--live", "--days", "2", "--case", "load", "--sessions-out",
                            tmp_path / "sim", *site, log=tmp_path / "sim.log")
        procs.append(sim)
        (night0,) = _nights(db_path, 1, 60)
        if not night0[2]:  # the gate kept greedy: an operator makes the candidate drive, so that one does
            assert _evfleet("model", "promote", db_path, f"m{night0[1]}").returncode == 0
        driving = f"fqi m{night0[1]}"
        t_drive = tel.wait(lambda t: t["policy"] == driving, 10)["time"]
        tel.wait(lambda t: t["time"] >= t_drive + 4 * 3600, 10)  # mid-day 1, a model driving
        os.kill(first.pid, signal.SIGKILL)
        first.wait(10)
        killed_at = max(t["time"] for t in tel.items)
        time.sleep(1.0)  # the stations go on (their commands lapse: the fail-safe)
        second = start_service(*agg_args, log=tmp_path / "agg2.log")
        procs.append(second)
        assert sim.wait(120) == 0, (tmp_path / "sim.log").read_text()
        nights = _nights(db_path, 2, 60)
        second.send_signal(signal.SIGTERM)
        assert second.wait(30) == 130
    after = [t for t in tel.items if t["time"] > killed_at]
    assert after and after[0]["policy"] == driving  # the model that was driving drives again, from its first step
    back = after[0]["time"]
    epoch = datetime.fromisoformat(f"{START}T00:00:00-08:00").timestamp()
    db = sqlite3.connect(db_path)
    # Every control step whose commands went out is in the history, but for the one in flight at the kill (and the
    # restarted aggregator's decision at once, before its first step on the grid: no step of the grid).
    steps = {round(r[0] / 600) for r in db.execute("SELECT time_s FROM steps")}
    went_out = {round((t["time"] - t["time"] % 600) / 600) for t in tel.items
                if t is not after[0] and t["time"] >= epoch}
    lost = sorted(went_out - steps)
    assert len(lost) <= 1 and all(abs(k * 600 - killed_at) <= 1200 for k in lost), lost
    assert max(steps) * 600 > back  # the restarted one records on
    # Learning resumed: transitions after the kill, and the night after it refit on everything up to it.
    assert db.execute("SELECT COUNT(*) FROM transitions WHERE day = 1 AND recorded_at > ?",
                      (time.time() - 120,)).fetchone()[0] > 0 and [n[0] for n in nights] == [0, 1]
    n1 = db.execute("SELECT n_transitions FROM models WHERE night = 1").fetchone()[0]
    assert n1 == db.execute("SELECT COUNT(*) FROM transitions WHERE day <= 1").fetchone()[0]
    # The stays: none twice; every stay that began before the last step written down is there from its own
    # plug-in, and if it also ended before it, with its own unplug; every stay the restarted aggregator saw
    # whole is there as it was. (One that began and ended while nobody watched is not; one that began in the
    # step in flight is seen from when the restarted aggregator first saw it.)
    stays = {(st, p): u for st, p, u in db.execute("SELECT station_id, plugged_s, unplugged_s FROM stays")}
    assert len(stays) == db.execute("SELECT COUNT(*) FROM stays").fetchone()[0]
    produced = [p[:3] for p in produced_sessions(tmp_path / "sim" / "sessions.csv")]
    committed = max(t for (t,) in db.execute("SELECT time_s FROM steps WHERE time_s <= ?", (killed_at,)))
    for station, arrival, departure in produced:
        if arrival < committed:
            assert (station, arrival) in stays
            if departure < committed:
                assert stays[(station, arrival)] == departure
        elif arrival > back:
            assert stays.get((station, arrival)) == departure
    assert sum(1 for p in produced if p[1] < committed or p[1] > back) > 40
    assert "driving: m" in (tmp_path / "agg2.log").read_text()
    db.close()
