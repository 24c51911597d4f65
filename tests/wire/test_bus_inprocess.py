"""The services as threads on one loopback router: exact trajectories, batched and per-EV, any policy."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.sim.simulator import simulate, simulated_daily_kwh
from common.wire.bus import BusConfig, free_port, open_session, router_config
from services.aggregator.service import AggregatorOptions, run_aggregator
from services.charger_sim.service import SimOptions, run_charger_sim
from services.pv_feed.service import PVOptions, run_pv_feed

pytestmark = pytest.mark.slow


def run_bus(config: Config, case: Case, policy: str, days: int, batch: bool, speed: float = 0.0,
            step_timeout_s: float = 30.0, agg: dict | None = None, sim: dict | None = None):
    ep = f"tcp/127.0.0.1:{free_port()}"
    bus = BusConfig(connect=(ep,), site="inproc")
    res: dict = {}
    errors: list[BaseException] = []

    def guard(name, fn):
        def body():
            try:
                res[name] = fn()
            except BaseException as exc:  # surfaced in the test thread below
                errors.append(exc)
        return threading.Thread(target=body, daemon=True)

    with open_session(router_config(ep)):
        threads = [
            guard("agg", lambda: run_aggregator(config, bus, case, make_policy(policy),
                                                AggregatorOptions(start_timeout_s=60, step_timeout_s=step_timeout_s,
                                                                  expected_daily_kwh=simulated_daily_kwh(config),
                                                                  **(agg or {})))),
            guard("pv", lambda: run_pv_feed(config, bus, PVOptions(start_timeout_s=60,
                                                                   step_timeout_s=step_timeout_s))),
        ]
        for t in threads:
            t.start()
        stats = run_charger_sim(config, bus, SimOptions(days=days, batch=batch, ack_timeout_s=30, speed=speed,
                                                        start_timeout_s=60, wait_for=("aggregator", "pv_feed"),
                                                        **(sim or {})))
        for t in threads:
            t.join(60)
    assert not errors, errors
    return res["agg"], stats


@pytest.mark.parametrize(("case", "policy", "batch"), [
    (Case.load, "random", True), (Case.pv, "uncontrolled", False), (Case.ramp, "latest", True),
])
def test_bus_trajectory_is_in_process_one(case, policy, batch):
    config = Config(seed=5, case=case).with_fleet_size(60)
    got, stats = run_bus(config, case, policy, 1, batch)
    ref = simulate(config, make_policy(policy), 1, case)
    for col, values in ref.trace.items():
        np.testing.assert_array_equal(got.trace[col], values, err_msg=col)
    assert got.days == ref.days
    assert stats["rejected"] == {}
    assert stats["statuses"] == 60 * (config.time.steps_per_day + 1)  # every EV, every step, nothing lost


def test_a_paced_run_slower_than_the_step_timeouts_finishes():
    """Steps of 0.5 s wall against timeouts of 0.2 s: while the simulator's token is up, the aggregator
    and the PV feed keep waiting (a run at --speed 1 has 10-minute steps)."""
    config = Config.model_validate({"seed": 5, "time": {"sim_step_min": 60, "control_step_min": 60}})
    config = config.with_fleet_size(15)
    got, stats = run_bus(config, Case.pv, "greedy", 1, True, speed=3600 / 0.5, step_timeout_s=0.2)
    ref = simulate(config, make_policy("greedy"), 1, Case.pv)
    for col, values in ref.trace.items():
        np.testing.assert_array_equal(got.trace[col], values, err_msg=col)
    assert stats["orphan_steps"] == 0


@pytest.mark.parametrize("epoch", ["2020-03-07T00:00:00", "2020-10-31T00:00:00"])
def test_bus_trajectory_across_a_dst_switch(epoch):
    """Lockstep over a 23- and a 25-hour day: the simulator's side publishes the curve on the wall clock, the
    aggregator finds the day's steps from its own calendar, and both equal the in-process run."""
    config = Config.model_validate({"seed": 2, "case": "load", "time": {"epoch": epoch}}).with_fleet_size(12)
    got, stats = run_bus(config, Case.load, "greedy", 2, True)
    ref = simulate(config, make_policy("greedy"), 2, Case.load)
    assert len(ref.trace["step"]) in (144 + 138, 144 + 150)
    for col, values in ref.trace.items():
        np.testing.assert_array_equal(got.trace[col], values, err_msg=col)
    assert got.days == ref.days and stats["rejected"] == {}


def test_deadline_misses_measured_from_the_statuses_equal_the_simulators():
    """Stations too slow for their drivers (0.3 kW): the aggregator counts the misses and their shortfall from
    the statuses that show the EVs gone, and they equal the simulator's own figures to the last bit."""
    config = Config.model_validate({"seed": 3, "case": "ramp", "fleet": {"charge_power_kw": 0.3}}).with_fleet_size(10)
    got, stats = run_bus(config, Case.ramp, "latest", 2, False)
    ref = simulate(config, make_policy("latest"), 2, Case.ramp)
    assert sum(d.deadline_misses for d in ref.days) > 0
    assert got.days == ref.days and stats["rejected"] == {}


@pytest.mark.parametrize("batch", [False, True])
def test_bus_trajectory_of_a_mixed_modulating_fleet(batch):
    """3.7–22 kW stations, modulating: the commands carry the marginal EV's kW limit, the simulated stations
    follow it, and the run equals the in-process one."""
    kinds = [{"share": 0.5, "max_power_kw": 3.7, "min_power_kw": 1.4, "modulating": True},
             {"share": 0.3, "max_power_kw": 11.0, "min_power_kw": 4.1, "modulating": True},
             {"share": 0.2, "max_power_kw": 22.0}]
    config = Config.model_validate({"seed": 6, "case": "load", "fleet": {"n_evs": 15, "chargers": kinds}})
    got, stats = run_bus(config, Case.load, "greedy", 1, batch)
    ref = simulate(config, make_policy("greedy"), 1, Case.load)
    for col, values in ref.trace.items():
        np.testing.assert_array_equal(got.trace[col], values, err_msg=col)
    assert got.days == ref.days and stats["rejected"] == {}


def test_a_lockstep_run_on_a_purchased_curve_from_a_file():
    """`aggregator --reference FILE` in sim mode: a daily profile, bought again every day (the file's days are
    handed out as the run reaches them), and nothing from the simulator's side (`reference_case` pv: none)."""
    from services.reference_feed.curve import Curve

    profile = np.where(np.arange(24) % 3 == 0, 6.0, 2.0)  # kW per hour
    config = Config(seed=4, case=Case.load).with_fleet_size(8)
    got, _ = run_bus(config, Case.load, "greedy", 2, True, agg={"reference": Curve(daily=(60.0, profile))},
                     sim={"reference_case": Case.pv})
    np.testing.assert_array_equal(got.trace["signal_kw"], np.tile(np.repeat(profile, 6), 2))
