from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.sim.simulator import simulated_daily_kwh
from common.wire.messages import ChargeCommand, EVStatus, Tick
from services.aggregator.core import AggregatorCore
from services.charger_sim.service import Stations, ev_ids
from services.clock import SimClock
from services.pv_feed.service import CsvPV


def evfleet(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services", *args], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("args", [
    ["up", "--case", "pv", "--policy", "nope", "--days", "1"],
    ["up", "--case", "pv", "--days", "1"],
    ["up", "--case", "pv", "--policy", "greedy", "--model", "m.json"],
    ["aggregator", "--policy", "greedy", "--site", "bad/site"],
    ["up", "--case", "pv", "--policy", "greedy", "--config", "/nonexistent.toml"],
    ["up", "--case", "load", "--policy", "greedy", "--learn", "--days", "1"],
    ["aggregator", "--live", "--learn", "--policy", "random", "--out", "x"],
    ["aggregator", "--learn", "--policy", "random"],
    ["aggregator", "--policy", "typo", "--model", "missing.npz"],  # a request to fix: no greedy fallback
    ["aggregator", "--live", "--learn"],  # no file to learn in
    ["aggregator", "--policy", "greedy", "--clock-speed", "10"],  # lockstep: the ticks are the clock
    ["charger-sim", "--live", "--batch"],
    ["model", "list", "/nonexistent.sqlite"],
    ["model", "promote", "/nonexistent.sqlite", "mx"],
    ["history", "export", "/nonexistent.sqlite", "--format", "xml"],
])
def test_bad_arguments_exit_2_with_one_line(args):
    proc = evfleet(*args)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("evfleet: error:"), proc.stderr


def test_model_without_learner_is_one_clear_line(tmp_path):
    model = tmp_path / "m.bin"
    model.write_bytes(b"x")
    proc = evfleet("up", "--case", "load", "--model", str(model), "--days", "1")
    assert proc.returncode == 2
    try:
        import common.learn.fqi  # noqa: F401
    except ImportError:
        assert "no learner" in proc.stderr


def test_schema_command_writes_every_message(tmp_path):
    proc = evfleet("schema", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "ev_status.schema.json").exists() and (tmp_path / "telemetry.schema.json").exists()


def test_clock_round_trips_whole_minutes():
    clock = SimClock(Config())
    for m in (0, 10, 1430, 1440 * 365 + 70):
        assert clock.minutes(clock.epoch(m)) == m
    assert clock.step_of(clock.step_epoch(12345)) == 12345


def test_failsafe_full_power_without_valid_command():
    config = Config(seed=2).with_fleet_size(20)
    st = Stations(config)
    st.fleet.advance_events()
    can = st.fleet.plugged & (st.fleet.soc < 1)
    assert can.any()
    st.charge()  # no command ever came: every plugged EV below full charges
    assert np.array_equal(st.fleet.power_kw > 0, can)
    now = st.clock.epoch(st.fleet.now)
    for i, ev in enumerate(st.ids):
        st.apply(ChargeCommand(seq=i, time=now, ev_id=ev, power_kw=0.0, forced=False, valid_until=now + 60))
    st.charge()  # valid idle commands: nobody charges
    assert not (st.fleet.power_kw > 0).any()
    st.charge()  # the commands expired (now + 60 s < the next step): full power again
    assert (st.fleet.power_kw > 0).any()
    assert not st.apply(ChargeCommand(seq=0, time=now, ev_id="stranger", power_kw=5, forced=False,
                                   valid_until=now + 60))
    assert st.rejected == {"unknown_ev": 1}


def test_ids_sort_like_slots():
    ids = ev_ids(12000)
    assert ids == sorted(ids)


def _status(ev: str, time: float, departure: float, needed: float) -> EVStatus:
    return EVStatus(seq=0, time=time, ev_id=ev, station_id="s", plugged=True, departure=departure,
                    energy_needed_kwh=needed, energy_to_full_kwh=needed, power_kw=0.0, max_power_kw=5.0)


def test_aggregator_learns_unseen_evs_and_grows():
    config = Config().with_fleet_size(2)
    core = AggregatorCore(config, Case.load, make_policy("uncontrolled"), simulated_daily_kwh(config))
    clock = SimClock(config)
    t0 = clock.step_epoch(0)
    for i, ev in enumerate(["z-late", "a-early", "m-mid"]):  # three EVs for two slots, out of id order
        core.on_status(_status(ev, t0, t0 + 3600 * (i + 1), 5.0))
    out = core.on_tick(Tick(seq=0, time=t0, step=0, statuses=3))
    assert core.view.n >= 3 and core.intake.ids == ["z-late", "a-early", "m-mid"]
    assert core.view.tie_rank[:3].tolist() == [2, 0, 1]  # ties by id, not by arrival
    assert sorted(c.ev_id for _, c in out.commands) == ["a-early", "m-mid", "z-late"]
    assert all(c.power_kw == 5.0 for _, c in out.commands)  # uncontrolled
    late = _status("new-one", clock.step_epoch(1), clock.step_epoch(1) + 600, 5.0)  # critical on arrival
    core.on_status(late)
    out = core.on_tick(Tick(seq=1, time=clock.step_epoch(1), step=1, statuses=1))
    assert [(c.ev_id, c.power_kw, c.forced) for _, c in out.commands] == [("new-one", 5.0, True)]
    assert out.telemetry is not None and out.telemetry.step == 0


def test_csv_pv_mean_and_hold(tmp_path):
    path = tmp_path / "pv.csv"
    path.write_text("time,kw\n2020-04-01T10:00:00-07:00,10\n2020-04-01T10:05:00-07:00,20\n"
                    "2020-04-01T11:00:00-07:00,30\n")
    pv = CsvPV(path)
    start = pv.t[0]
    assert pv.mean_kw(start, 600) == 15.0
    assert pv.mean_kw(start + 1200, 600) == 20.0  # held
    assert pv.mean_kw(start - 600, 600) == 0.0


@pytest.mark.slow
def test_up_with_batched_messages_and_pv_csv(tmp_path):
    proc = evfleet("up", "--case", "load", "--policy", "greedy", "--days", "1", "--evs", "40", "--batch",
                   "--out", str(tmp_path / "o"))
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "o" / "summary.json").exists()


def test_up_learn_refuses_an_earlier_run_in_its_out_dir(tmp_path):
    (tmp_path / "site.sqlite").write_bytes(b"")
    proc = evfleet("up", "--case", "load", "--learn", "--days", "1", "--out", str(tmp_path))
    assert proc.returncode == 2 and "holds an earlier run" in proc.stderr, proc.stderr
