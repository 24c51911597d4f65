"""The MPC baseline: its programs on hand-made fleets, and whole runs that stay feasible."""

from __future__ import annotations

import numpy as np
import pytest

from common.control.mpc import MPC
from common.control.policy import Decision
from common.control.state import all_feature_names, fleet_sets
from common.model.config import Case, Config
from common.sim.simulator import simulate
from tests.conftest import make_view

CFG = Config()
NOW = 600  # 10:00 of day 0


def _decision(rows: list[dict], case: Case, ahead: np.ndarray, signal: np.ndarray | None = None,
              i2: float = 3.0, arrivals: np.ndarray | None = None) -> Decision:
    view = make_view(rows)
    sets = fleet_sets(view, NOW, CFG)
    names = all_feature_names(case)
    state = np.zeros(len(names))
    if case is Case.pv:
        state[names.index("I2")] = i2
    signal = ahead[:2] if signal is None else signal
    return Decision(case, 0, NOW, state, names, sets, view, np.asarray(signal, float), 10, np.asarray(ahead, float),
                    expected_arrivals=None if arrivals is None else lambda: arrivals)


def test_the_qp_follows_a_reference_the_fleet_can_follow() -> None:
    rows = [{"departure": NOW + 600, "needed": 0.0, "to_full": 30.0} for _ in range(10)]  # room for 10 h at 20 kW
    mpc = MPC(margin_steps=0)
    mpc.reset(CFG, Case.load)
    plan = mpc.plan(_decision(rows, Case.load, np.full(84, 20.0)))
    np.testing.assert_allclose(plan, [20.0, 20.0], atol=1e-3)


def test_the_qp_charges_ahead_of_the_reference_what_deadlines_need() -> None:
    # Reference 0 for the next hour, then 30 kW; four EVs need 2.5 kWh each within 40 min: the plan
    # delivers it now, against the zero reference, spread evenly (15 kW over 40 min).
    rows = [{"departure": NOW + 40, "needed": 2.5, "to_full": 2.5} for _ in range(4)]
    ahead = np.concatenate([np.zeros(6), np.full(78, 30.0)])
    mpc = MPC(margin_steps=0)
    mpc.reset(CFG, Case.load)
    plan = mpc.plan(_decision(rows, Case.load, ahead))
    np.testing.assert_allclose(plan, [15.0, 15.0], atol=1e-3)


def test_the_lp_uses_pv_and_takes_grid_energy_only_for_a_target() -> None:
    pv = np.concatenate([np.full(12, 12.0), np.zeros(72)])
    rows = [{"departure": NOW + 600, "needed": 0.0, "to_full": 20.0} for _ in range(5)]
    mpc = MPC(margin_steps=0)
    mpc.reset(CFG, Case.pv)
    plan = mpc.plan(_decision(rows, Case.pv, pv / 0.97, signal=np.full(2, 12.0)))  # ahead = clear sky × 0.97
    np.testing.assert_allclose(plan, [12.0, 12.0], atol=1e-3)  # as much as the PV, no more
    needy = [{"departure": NOW + 20, "needed": 1.5, "to_full": 1.5}]
    plan = mpc.plan(_decision(needy, Case.pv, np.zeros(84), signal=np.zeros(2)))
    np.testing.assert_allclose(plan.sum() * 10 / 60, 1.5, atol=1e-3)  # the target, from the grid, no more


def test_it_knows_only_the_evs_plugged_now() -> None:
    here = {"departure": NOW + 600, "needed": 0.0, "to_full": 3.0}
    mpc = MPC(margin_steps=0)
    mpc.reset(CFG, Case.load)
    alone = mpc.plan(_decision([here], Case.load, np.full(84, 40.0)))
    with_away = mpc.plan(_decision([here, {"plugged": False, "to_full": 50.0}], Case.load, np.full(84, 40.0)))
    np.testing.assert_allclose(with_away, alone, atol=1e-6)  # the EV on the road brings no room
    np.testing.assert_allclose(alone, [0.3, 0.3], atol=1e-3)  # 3 kWh over the 10 h it stays
    assert len(mpc.solve_seconds) == 2


def test_with_the_arrivals_it_expects_it_leaves_them_the_curve_they_will_fill() -> None:
    # One EV with 3 kWh of room for 10 h under a flat 40 kW curve: alone it spreads them (0.3 kW). When drivers
    # are expected to bring the curve's energy from the next hour on, the hour before is the plugged EV's: 3 kW.
    here = {"departure": NOW + 600, "needed": 0.0, "to_full": 3.0}
    ahead = np.full(84, 40.0)
    arriving = np.concatenate([np.zeros(5), np.full(79, 40.0 * 10 / 60)])  # kWh per 10-min step, from 11:00 on
    mpc = MPC(margin_steps=0, arrival_h=0.25)
    mpc.reset(CFG, Case.load)
    np.testing.assert_allclose(mpc.plan(_decision([here], Case.load, ahead, arrivals=arriving)), [3.0, 3.0],
                               atol=1e-3)
    np.testing.assert_allclose(mpc.plan(_decision([here], Case.load, ahead)), [0.3, 0.3], atol=1e-3)
    ignoring = MPC(margin_steps=0, arrivals=False)
    ignoring.reset(CFG, Case.load)
    np.testing.assert_allclose(ignoring.plan(_decision([here], Case.load, ahead, arrivals=arriving)), [0.3, 0.3],
                               atol=1e-3)


def test_the_plan_counts_what_dispatch_forces_within_the_margin() -> None:
    # Due in 20 min with 20 min of charging at 5 kW to go: critical, so dispatch charges it through the control step
    # whatever the plan. Inside the 2-step margin the program would not see it and would plan the curve without it.
    rows = [{"departure": NOW + 20, "needed": 5.0 * 20 / 60, "to_full": 10.0},
            {"departure": NOW + 600, "needed": 0.0, "to_full": 5.0}]
    mpc = MPC()
    mpc.reset(CFG, Case.load)
    d = _decision(rows, Case.load, np.full(84, 6.0))
    assert d.sets.critical.tolist() == [True, False]
    plan = mpc.plan(d)
    # The forced 5 kW now; the other's 5 kWh go to the hours where the curve lacks all 6 kW (not 0.5 kW now and then
    # as if the forced EV were not there).
    np.testing.assert_allclose(plan, [5.0, 5.0], atol=1e-3)


@pytest.mark.parametrize("case", [Case.load, Case.ramp, Case.pv])
def test_whole_runs_stay_feasible_and_meet_every_target(case) -> None:
    cfg = Config(seed=3).with_fleet_size(25)
    mpc = MPC()
    r = simulate(cfg, mpc, 2, case)
    assert mpc.failures == 0  # every step the program's: a failed solve acts like greedy, which passes the rest
    assert all(d.deadline_misses == 0 for d in r.days)
    assert np.all((r.trace["action"] >= r.trace["n_min"]) & (r.trace["action"] <= r.trace["n_max"]))
    assert len(mpc.solve_seconds) == 2 * cfg.time.controls_per_day
