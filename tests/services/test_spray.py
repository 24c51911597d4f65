"""Garbage at every key while a day runs (issue 6 item 1): the trajectory equals the clean run's.

`evfleet up` runs in lockstep as separate processes; a `Sprayer` in this process answers every real
message on the bus with a damaged one on the same key (garbage bytes, other schema versions,
out-of-range values, unknown and missing fields, replays, older sequence numbers, bad columns,
floods). Every one must be rejected and counted, and the files must equal `evfleet simulate`'s.
"""

from __future__ import annotations

import subprocess
import sys
import threading

import pytest

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.sim.results import write_summary, write_trace
from common.sim.simulator import simulate
from common.wire.bus import BusConfig, Keys, free_port, open_session
from common.wire.messages import MessageError, Telemetry, decode
from services.chaos import Sprayer

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("case,batch", [(Case.pv, False), (Case.load, True)], ids=["pv-per-ev", "load-batch"])
def test_a_day_under_spray_equals_the_clean_run(case, batch, tmp_path):
    days, seed, evs = 1, 5, 60
    port = free_port()
    site = "up"  # the site `evfleet up` runs on; the port keeps parallel runs apart
    bus = BusConfig(site=site, connect=(f"tcp/127.0.0.1:{port}",))
    out = tmp_path / "up"
    cmd = [sys.executable, "-m", "services", "up", "--case", case.value, "--policy", "greedy", "--days", str(days),
           "--seed", str(seed), "--evs", str(evs), "--speed", "0", "--port", str(port), "--out", str(out)]
    if batch:
        cmd.append("--batch")
    last_tel: list[Telemetry] = []
    bad_tel = [0]

    def on_tel(sample) -> None:  # monitors see garbage on the telemetry key too, and must skip it
        try:
            last_tel.append(decode(sample.payload.to_bytes(), Telemetry))
        except MessageError:
            bad_tel[0] += 1

    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sprayer = Sprayer(bus, ratio=1.0, flood=300, flood_every=500, seed=seed)
    try:
        sprayer.start()
        with open_session(bus) as z:
            sub = z.declare_subscriber(Keys(site).telemetry, on_tel)
            stdout, stderr = proc.communicate(timeout=240)
            sub.undeclare()
    finally:
        stats = sprayer.stop()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr + stdout
    # How much damage lands inside the run depends on scheduling (the sprayer answers real messages
    # from a thread of its own), so nothing below is an absolute count: each figure is held against
    # the sprayer's own books or the aggregator's, which must agree whatever the machine's load.
    steps = days * Config().time.steps_per_day
    # Every step has at least a tick, an ack and a telemetry message besides the statuses: the sprayer
    # was on the bus for (at least a large part of) the run, and answered every real message it saw.
    assert stats.seen >= 3 * steps // 2, stats
    assert stats.answered == stats.seen, stats  # ratio 1.0
    assert stats.replies + stats.unsent + stats.dropped == stats.answered, stats  # nothing unaccounted for
    assert stats.replies >= stats.answered // 2, stats  # most answers went out while the run was on
    assert len(stats.by_kind) >= 8, stats  # the damage was varied

    config = Config().with_overrides(seed=seed, case=case.value).with_fleet_size(evs)
    ref = simulate(config, make_policy("greedy"), days, case)
    write_summary(ref, config, tmp_path / "summary.json")
    write_trace(ref, tmp_path / "trace.csv")
    assert (out / "trace.csv").read_text() == (tmp_path / "trace.csv").read_text()
    assert (out / "summary.json").read_text() == (tmp_path / "summary.json").read_text()

    keys = Keys(site)
    assert last_tel and 0 < bad_tel[0] <= stats.by_key.get(keys.telemetry, 0)
    rejected = last_tel[-1].rejected  # the aggregator counts by reason, in its telemetry
    for reason in ("not_msgpack", "version", "duplicate", "out_of_order"):
        assert rejected.get(reason, 0) > 0, rejected
    # What the aggregator listens to: statuses (per EV or per gateway), PV samples and ticks. All the
    # damage sent there and nothing else is rejected (a real message rejected would be a bug), and
    # what arrives after its last telemetry (the closing tick's answers) is not in that count yet.
    to_aggregator = sum(n for key, n in stats.by_key.items()
                        if key.endswith("/status") or key.startswith(keys.pv("")) or key == keys.clock)
    assert to_aggregator // 2 <= sum(rejected.values()) <= to_aggregator, (rejected, to_aggregator)
    sim_log = (out / "logs" / "charger_sim.log").read_text()
    assert "duplicate" in sim_log and "not_msgpack" in sim_log  # the stations reject commands' garbage too


def test_the_aggregator_keeps_up_under_a_flood_from_one_key():
    """A flood of garbage on one EV's key costs the guard a lookup per sample beyond its raw cap."""
    from common.wire.bus import Inbox
    from common.wire.messages import EVStatus

    inbox = Inbox("t")
    inbox.guard.raw_limit = 1000
    key = "evfleet/t/ev/ev-1/status"
    done = threading.Event()

    def flood() -> None:
        for _ in range(50_000):
            inbox.admit(key, b"\xc1", EVStatus)
        done.set()

    t = threading.Thread(target=flood)
    t.start()
    t.join(60)
    assert done.is_set()
    got = inbox.rejected.snapshot()
    assert got == {"not_msgpack": 1000, "flood": 49_000}
    assert inbox.log.lines <= 2  # one line per reason
