"""The site's power limit (`site.max_kw`): H_t capped, least laxity first, `capped` counted, and the oracle and MPC
under it (docs/design.md §3.4)."""

from __future__ import annotations

import numpy as np
import pytest

from common.control.controller import Controller
from common.control.dispatch import commanded_kw, dispatch
from common.control.mpc import MPC
from common.control.registry import make_policy
from common.control.state import fleet_sets
from common.model.config import Case, Config, parse_config
from common.model.report import Report
from common.sim.simulator import simulate
from common.yardstick.oracle import OracleError, solve_oracle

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
    with pytest.raises(OracleError, match="site.max_kw"):  # targets that cannot fit: said, not hidden
        solve_oracle(limited(3.5, seed=2, fleet={"n_evs": 10}), Case.load, 1)


def test_mpc_plans_and_acts_under_the_limit():
    cfg = limited(15.0, seed=1, fleet={"n_evs": 20})
    mpc = MPC()
    r = simulate(cfg, mpc, 1, Case.load)
    assert r.trace["fleet_kw"].max() <= 15.0 + 1e-9
    assert mpc.failures == 0
