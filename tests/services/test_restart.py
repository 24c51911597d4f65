"""Restart without loss (issue 6 item 3): `kill -9` the learning aggregator mid-run, start it again.

Real processes on a loopback router: the stations run on their fail-safe while the aggregator is
down (no deadline missed), the new aggregator joins at the next tick, and the experience store
holds exactly the control steps an aggregator lived through — each transition once.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import threading
import time

import msgpack
import numpy as np
import pytest

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.sim.simulator import simulated_daily_kwh
from common.wire.bus import BusConfig, Inbox, Keys, free_port, open_session, router_config
from services.aggregator.core import AggregatorCore
from services.aggregator.learn import lived_transitions
from services.aggregator.service import recover_statuses
from services.charger_sim.service import LastStatuses, Stations
from tests.conftest import kill_all, start_service

SITE = "restart"
DAYS = 3
SPD, SPC = 144, 2
KILL_AT = SPD + 41  # an ack of a simulation step between two control steps, on day 1


@pytest.mark.slow
def test_kill_9_aggregator_mid_learning_run_loses_and_duplicates_nothing(tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    common = ["--site", SITE, "--connect", ep, "--evs", "40", "--seed", "3"]
    agg_args = ["aggregator", "--case", "load", "--learn", "--trees", "8", "--iterations", "8", "--no-sync-refit",
                "--out", str(tmp_path / "agg"), *common]
    total = DAYS * SPD
    procs: list[subprocess.Popen] = []
    acks: list[tuple[int, int]] = []
    killed = threading.Event()
    try:
        procs.append(start_service("router", "--listen", ep, log=tmp_path / "router.log"))
        time.sleep(0.5)
        with open_session(BusConfig(site=SITE, connect=(ep,))) as z:
            first = start_service(*agg_args, log=tmp_path / "agg1.log")
            procs.append(first)

            def on_ack(sample) -> None:
                m = msgpack.unpackb(sample.payload.to_bytes())
                acks.append((m["seq"], m["step"]))
                if m["step"] == KILL_AT and not killed.is_set():
                    os.kill(first.pid, signal.SIGKILL)  # idle: waiting for the next step's statuses
                    killed.set()

            sub = z.declare_subscriber(Keys(SITE).ack, on_ack)
            # 0.02 s per step; without an aggregator 0.1 s at least, so that the outage's steps (246 at most) last
            # longer than the second aggregator takes to start: at the run's pace (5 s) a loaded machine's was
            # slower, and the stations ended the run on the fail-safe before it joined.
            sim = start_service("charger-sim", "--days", str(DAYS), "--speed", "30000", "--wait-for", "aggregator",
                                "--ack-timeout", "30", "--absent-step", "0.1", "--stats", str(tmp_path / "sim.json"),
                                *common, log=tmp_path / "sim.log")
            procs.append(sim)
            assert killed.wait(120), (tmp_path / "agg1.log").read_text()
            first.wait(10)
            time.sleep(1.0)  # the stations run on the fail-safe meanwhile
            second = start_service(*agg_args, log=tmp_path / "agg2.log")
            procs.append(second)
            assert sim.wait(180) == 0, (tmp_path / "sim.log").read_text()
            assert second.wait(60) == 0, (tmp_path / "agg2.log").read_text()
            sub.undeclare()
    finally:
        kill_all(procs)

    stats = json.loads((tmp_path / "sim.json").read_text())
    assert stats["deadline_misses"] == 0 and stats["departures"] > 0
    assert stats["orphan_steps"] >= 10  # the outage was real: steps ran with no aggregator
    assert stats["steps"] == total

    db = sqlite3.connect(tmp_path / "agg" / "site.sqlite")
    rows = db.execute("SELECT day, step FROM transitions WHERE run = ?", (SITE,)).fetchall()
    db.close()
    stored = {tuple(r) for r in rows}
    assert len(rows) == len(stored)  # no transition twice
    expected, maybe = lived_transitions(acks, total, SPD, SPC)
    assert expected <= stored <= expected | maybe  # none lost, none invented
    # Steps nobody acked ran on the fail-safe. A rejoining aggregator may answer a tick or two the
    # stations sent before its token reached them (they did not wait for those).
    unacked = total - len({k for _, k in acks if k < total})
    assert stats["orphan_steps"] - 3 <= unacked <= stats["orphan_steps"]

    log2 = (tmp_path / "agg2.log").read_text()
    restart = next(i for i in range(1, len(acks)) if acks[i][0] <= acks[i - 1][0])  # the second's first ack
    first_last = max(step for _, step in acks[:restart])
    before = len({k for k in stored if k <= (first_last // SPD, first_last % SPD // SPC)})  # the first's, stored
    assert f"refit: {before} transitions" in log2  # the model is rebuilt from the store at start-up
    assert "0 already stored" in log2


def test_a_joining_aggregator_recovers_the_fleet_view_from_the_station_queryable():
    config = Config(seed=4).with_fleet_size(12)
    st = Stations(config)
    st.fleet.advance_events()
    keys = Keys("recover")
    ep = f"tcp/127.0.0.1:{free_port()}"
    fields = st.status_fields(0)
    last = LastStatuses()
    last.items = [(keys.status(f["ev_id"]), msgpack.packb(f, use_bin_type=True)) for f in fields]
    core = AggregatorCore(config, Case.load, make_policy("greedy"), simulated_daily_kwh(config))
    inbox = Inbox("test", rejected=core.rejected)
    inbox.guard.order(keys.status(fields[0]["ev_id"]), fields[0]["seq"], fields[0]["time"])  # one already seen
    with open_session(router_config(ep)), open_session(BusConfig(connect=(ep,), site="recover")) as a, \
            open_session(BusConfig(connect=(ep,), site="recover")) as b:
        q = a.declare_queryable(keys.all_status, last.on_query)
        try:
            time.sleep(0.3)
            added = recover_statuses(b, keys, inbox, core, fields[0]["time"])
        finally:
            q.undeclare()
    assert added == len(fields) - 1  # all but the one the subscription had already delivered
    assert core.rejected.snapshot() == {}
    core._apply_pending()
    rep = st.fleet.report()
    got = np.array([core.intake.slot_of.get(e, -1) for e in st.ids[1:]])
    assert (got >= 0).all()
    assert np.array_equal(core.view.plugged[got], rep.plugged[1:])
    plugged = rep.plugged[1:]
    assert np.allclose(core.view.energy_needed_kwh[got][plugged], rep.energy_needed_kwh[1:][plugged])
