"""The site's power limit (`site.max_kw`): H_t capped, least laxity first, `capped` counted, and the oracle and MPC
under it (docs/design.md §3.4)."""

from __future__ import annotations

import numpy as np
import pytest

from common.control.controller import Controller
from common.control.dispatch import commanded_kw, dispatch
from common.control.mpc import MPC, PROGRAMS
from common.control.policy import Decision
from common.control.registry import make_policy
from common.control.state import all_feature_names, fleet_sets
from common.model.config import Case, Config, parse_config
from common.model.station_report import Report
from common.sim.simulator import simulate
from common.yardstick.oracle import OracleError, solve_oracle
from tests.conftest import make_view

NOW = 600


def limited(max_kw: float, **more: object) -> Config:
    return parse_config({"site": {"max_kw": max_kw}, **more})


def view_of(rows: list[dict], controller: Controller) -> None:
    n = len(rows)
    col = lambda k, d: np.array([r.get(k, d) for r in rows], dtype=float)  # noqa: E731
    controller.view.apply(Report(np.ones(n, bool), col("departure", NOW + 600), col("needed", 1.0),
                                 col("to_full", 10.0), col("max", 5.0), np.full(n, np.nan), col("min", 0.0),
                                 np.array([r.get("modulating", False) for r in rows])))


def test_the_limit_caps_h_and_the_critical_set_goes_least_laxity_first():
    ctl = Controller(limited(11.0), Case.load, 4)
    # Three critical EVs (the first two tighter), one with slack: 4 × 5 kW against 11 kW.
    view_of([{"departure": NOW + 40, "needed": 2.0}, {"departure": NOW + 30, "needed": 2.0},
             {"departure": NOW + 20, "needed": 1.5}, {"departure": NOW + 900}], ctl)
    sets = fleet_sets(ctl.view, NOW, ctl.config)
    assert int(sets.critical.sum()) == 3 and sets.n_fit == 2
    assert (sets.n_min, sets.n_max) == (2, 2)
    assert sets.capped.tolist() == [True, False, False, False]  # the most laxity of the three waits
    on = dispatch(sets, ctl.view, 2)
    assert on.tolist() == [False, True, True, False]
    assert commanded_kw(sets, ctl.view, 2).sum() <= 11.0
    assert Controller(Config(), Case.load, 4).config.site.max_kw is None  # no limit unless configured


def test_a_modulating_marginal_ev_takes_what_the_limit_leaves():
    ctl = Controller(limited(10.0), Case.load, 2)
    view_of([{"departure": NOW + 900, "max": 7.4}, {"departure": NOW + 950, "max": 7.4, "min": 1.4,
                                                   "modulating": True}], ctl)
    sets = fleet_sets(ctl.view, NOW, ctl.config)
    assert sets.n_max == 2  # 7.4 + its 1.4 kW minimum fit
    kw = commanded_kw(sets, ctl.view, 2, target_kw=50.0)
    assert kw.tolist() == pytest.approx([7.4, 2.6])


@pytest.mark.parametrize("max_kw", [30.0, 12.0])
def test_a_day_under_a_binding_limit(max_kw):
    cfg = limited(max_kw, seed=1)
    r = simulate(cfg, make_policy("greedy"), 1, Case.load)
    free = simulate(Config(seed=1), make_policy("greedy"), 1, Case.load)
    assert free.trace["fleet_kw"].max() > max_kw  # it binds
    assert r.trace["fleet_kw"].max() <= max_kw + 1e-9
    day = r.days[0]
    assert day.capped == int(r.trace["capped"].sum()) > 0  # the critical set alone exceeded it at night
    assert day.deadline_misses > free.days[0].deadline_misses == 0  # and that cost deadlines, counted
    assert "capped" not in free.days[0].as_dict() and "capped" not in free.trace  # the paper's files as before


def test_the_oracle_keeps_the_fleet_under_the_limit():
    more = {"seed": 2, "fleet": {"n_evs": 20},
            "load": {"blocks": [{"start_h": 0, "end_h": 6, "share": 0.7}, {"start_h": 9, "end_h": 16, "share": 0.3}]}}
    for on_off in (False, True):
        free = solve_oracle(parse_config(more), Case.load, 1, on_off=on_off)
        capped = solve_oracle(limited(10.0, **more), Case.load, 1, on_off=on_off)
        assert free.fleet_kw.max() > 10.0 + 1e-6
        assert capped.fleet_kw.max() <= 10.0 + 1e-6
        assert capped.objective <= free.objective + 1e-6
    pv = {"seed": 2, "case": "pv", "fleet": {"n_evs": 10}}
    assert solve_oracle(limited(8.0, **pv), Case.pv, 1).fleet_kw.max() <= 8.0 + 1e-6
    with pytest.raises(OracleError, match=r"site\.max_kw"):  # targets that cannot fit: said, not hidden
        solve_oracle(limited(3.5, seed=2, fleet={"n_evs": 10}), Case.load, 1)


@pytest.mark.parametrize("program", PROGRAMS)
def test_mpc_plans_and_acts_under_the_limit(program):
    cfg = limited(15.0, seed=1, fleet={"n_evs": 20})
    mpc = MPC(program=program)
    r = simulate(cfg, mpc, 1, Case.load)
    assert r.trace["fleet_kw"].max() <= 15.0 + 1e-9
    assert mpc.failures == 0


def test_a_late_critical_arrival_charges_only_within_the_headroom():
    ctl = Controller(limited(12.0), Case.load, 4)
    view_of([{"departure": NOW + 900}, {"departure": NOW + 950}, {"departure": NOW + 990}, {"departure": NOW + 999}],
            ctl)
    ctl.view.plugged[2:] = False  # two arrive later
    d = ctl.decide(NOW)
    commands = ctl.command(d, 2)  # 10 kW of 12 on
    assert commands.n_capped == 0
    # Both arrive critical: only 2 kW are left, which neither of the 5 kW EVs fits into.
    ctl.view.plugged[2:] = True
    ctl.view.departure_min[2:] = NOW + 20
    ctl.view.energy_needed_kwh[2:] = 1.5
    new = ctl.admit_arrivals(commands, NOW + 10)
    assert new.tolist() == [False, False, True, True]
    assert commands.on.tolist() == [True, True, False, False] and commands.n_capped == 2
    assert commands.power_kw[commands.on].sum() <= 12.0
    free = Controller(Config(), Case.load, 1)
    view_of([{"departure": NOW + 20, "needed": 1.5}], free)
    assert free.no_commands().capped is None  # no limit, nothing counted


def test_telemetry_shows_the_limit_the_headroom_and_the_capped():
    from common.wire.messages import EVStatus, Telemetry, decode, encode
    from services.aggregator.core import AggregatorCore

    t0 = 1_585_724_400.0  # 2020-04-01 00:00 in Los Angeles, the epoch
    core = AggregatorCore(limited(11.0), Case.load, make_policy("uncontrolled"))
    for i, (dep_min, need) in enumerate([(20, 1.6), (30, 1.6), (40, 1.6), (900, 1.0)]):
        core.on_status(EVStatus(seq=0, time=t0, ev_id=f"ev-{i}", station_id="s", plugged=True,
                                departure=t0 + 60 * dep_min, energy_needed_kwh=need, energy_to_full_kwh=8.0,
                                power_kw=0.0, max_power_kw=5.0))
    tel = core.control_live(t0, 1500.0).telemetry
    assert (tel.n_min, tel.n_max, tel.capped) == (2, 2, 1)  # three critical, two fit, one capped
    assert tel.max_kw == 11.0 and tel.band_min_kw == tel.band_max_kw == 10.0
    assert tel.headroom_kw == 11.0 - tel.fleet_kw
    assert decode(encode(tel), Telemetry).headroom_kw == tel.headroom_kw  # on the wire as in the contract
    free = AggregatorCore(Config(), Case.load, make_policy("uncontrolled"))
    free.on_status(EVStatus(seq=0, time=t0, ev_id="ev-0", station_id="s", plugged=True, departure=t0 + 1200,
                            energy_needed_kwh=1.6, energy_to_full_kwh=8.0, power_kw=0.0, max_power_kw=5.0))
    tel = free.control_live(t0, 1500.0).telemetry
    assert tel.max_kw is None and tel.headroom_kw is None and tel.capped == 0 and tel.band_max_kw == 5.0


@pytest.mark.parametrize("case", [Case.load, Case.pv], ids=lambda c: c.value)
def test_mpc_under_a_limit_the_critical_set_exceeds(case):
    cfg = limited(12.0, seed=1, case=case.value)
    r = simulate(cfg, MPC(), 1, case)
    assert r.trace["fleet_kw"].max() <= 12.0 + 1e-9
    assert r.days[0].capped > 0


def test_evaluate_says_in_one_line_when_the_limit_leaves_the_oracle_no_schedule(tmp_path):
    import subprocess
    import sys

    (tmp_path / "tight.toml").write_text("[fleet]\nn_evs = 10\n[site]\nmax_kw = 3.5\n")
    proc = subprocess.run([sys.executable, "-m", "services", "evaluate", "--case", "load", "--days", "1", "--seed",
                           "2", "--config", str(tmp_path / "tight.toml"), "--out", str(tmp_path / "ev")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "site.max_kw 3.5 kW" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("program", PROGRAMS)
def test_the_mpc_plans_within_the_limit(program):
    # Six EVs with room for 10 h under a 30 kW curve; the site takes 12 kW: the plan is the limit, not the curve.
    cfg = limited(12.0)
    view = make_view([{"departure": NOW + 600, "needed": 0.0, "to_full": 30.0} for _ in range(6)])
    names = all_feature_names(Case.load)
    d = Decision(Case.load, 0, NOW, np.zeros(len(names)), names, fleet_sets(view, NOW, cfg), view, np.full(2, 30.0), 10,
                 np.full(84, 30.0))
    mpc = MPC(margin_steps=0, program=program)
    mpc.reset(cfg, Case.load)
    np.testing.assert_allclose(mpc.plan(d), [12.0, 12.0], atol=1e-2)
