"""The MPC baseline: its programs on hand-made fleets, and whole runs that stay feasible."""

from __future__ import annotations

import numpy as np
import pytest

from common.control.mpc import MPC, PROGRAMS, envelope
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


@pytest.mark.parametrize("program", PROGRAMS)
def test_the_qp_follows_a_reference_the_fleet_can_follow(program: str) -> None:
    rows = [{"departure": NOW + 600, "needed": 0.0, "to_full": 30.0} for _ in range(10)]  # room for 10 h at 20 kW
    mpc = MPC(margin_steps=0, program=program)
    mpc.reset(CFG, Case.load)
    plan = mpc.plan(_decision(rows, Case.load, np.full(84, 20.0)))
    np.testing.assert_allclose(plan, [20.0, 20.0], atol=1e-3)


@pytest.mark.parametrize("program", PROGRAMS)
def test_the_qp_charges_ahead_of_the_reference_what_deadlines_need(program: str) -> None:
    # Reference 0 for the next hour, then 30 kW; four EVs need 2.5 kWh each within 40 min: the plan
    # delivers it now, against the zero reference, spread evenly (15 kW over 40 min).
    rows = [{"departure": NOW + 40, "needed": 2.5, "to_full": 2.5} for _ in range(4)]
    ahead = np.concatenate([np.zeros(6), np.full(78, 30.0)])
    mpc = MPC(margin_steps=0, program=program)
    mpc.reset(CFG, Case.load)
    plan = mpc.plan(_decision(rows, Case.load, ahead))
    np.testing.assert_allclose(plan, [15.0, 15.0], atol=1e-3)


@pytest.mark.parametrize("program", PROGRAMS)  # the PV case keeps the per-EV LP under either
def test_the_lp_uses_pv_and_takes_grid_energy_only_for_a_target(program: str) -> None:
    pv = np.concatenate([np.full(12, 12.0), np.zeros(72)])
    rows = [{"departure": NOW + 600, "needed": 0.0, "to_full": 20.0} for _ in range(5)]
    mpc = MPC(margin_steps=0, program=program)
    mpc.reset(CFG, Case.pv)
    plan = mpc.plan(_decision(rows, Case.pv, pv / 0.97, signal=np.full(2, 12.0)))  # ahead = clear sky × 0.97
    np.testing.assert_allclose(plan, [12.0, 12.0], atol=1e-3)  # as much as the PV, no more
    needy = [{"departure": NOW + 20, "needed": 1.5, "to_full": 1.5}]
    plan = mpc.plan(_decision(needy, Case.pv, np.zeros(84), signal=np.zeros(2)))
    np.testing.assert_allclose(plan.sum() * 10 / 60, 1.5, atol=1e-3)  # the target, from the grid, no more


@pytest.mark.parametrize("program", PROGRAMS)
def test_it_knows_only_the_evs_plugged_now(program: str) -> None:
    here = {"departure": NOW + 600, "needed": 0.0, "to_full": 3.0}
    mpc = MPC(margin_steps=0, program=program)
    mpc.reset(CFG, Case.load)
    alone = mpc.plan(_decision([here], Case.load, np.full(84, 40.0)))
    with_away = mpc.plan(_decision([here, {"plugged": False, "to_full": 50.0}], Case.load, np.full(84, 40.0)))
    np.testing.assert_allclose(with_away, alone, atol=1e-6)  # the EV on the road brings no room
    np.testing.assert_allclose(alone, [0.3, 0.3], atol=1e-3)  # 3 kWh over the 10 h it stays
    assert len(mpc.solve_seconds) == 2


@pytest.mark.parametrize("program", PROGRAMS)
def test_with_the_arrivals_it_expects_it_leaves_them_the_curve_they_will_fill(program: str) -> None:
    # One EV with 3 kWh of room for 10 h under a flat 40 kW curve: alone it spreads them (0.3 kW). When drivers
    # are expected to bring the curve's energy from the next hour on, the hour before is the plugged EV's: 3 kW.
    here = {"departure": NOW + 600, "needed": 0.0, "to_full": 3.0}
    ahead = np.full(84, 40.0)
    arriving = np.concatenate([np.zeros(5), np.full(79, 40.0 * 10 / 60)])  # kWh per 10-min step, from 11:00 on
    mpc = MPC(margin_steps=0, arrival_h=0.25, program=program)
    mpc.reset(CFG, Case.load)
    np.testing.assert_allclose(mpc.plan(_decision([here], Case.load, ahead, arrivals=arriving)), [3.0, 3.0],
                               atol=1e-3)
    np.testing.assert_allclose(mpc.plan(_decision([here], Case.load, ahead)), [0.3, 0.3], atol=1e-3)
    ignoring = MPC(margin_steps=0, arrivals=False, program=program)
    ignoring.reset(CFG, Case.load)
    np.testing.assert_allclose(ignoring.plan(_decision([here], Case.load, ahead, arrivals=arriving)), [0.3, 0.3],
                               atol=1e-3)


@pytest.mark.parametrize("program", PROGRAMS)
def test_the_plan_counts_what_dispatch_forces_within_the_margin(program: str) -> None:
    # Due in 20 min with 20 min of charging at 5 kW to go: critical, so dispatch charges it through the control step
    # whatever the plan. Inside the 2-step margin the program would not see it and would plan the curve without it.
    rows = [{"departure": NOW + 20, "needed": 5.0 * 20 / 60, "to_full": 10.0},
            {"departure": NOW + 600, "needed": 0.0, "to_full": 5.0}]
    mpc = MPC(program=program)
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


def test_the_envelope_bounds_what_the_fleet_can_take_by_a_time_and_after_it() -> None:
    # Two blocks of 1 h; EV 0 may take 5 kW in block 0 only and needs 4 kWh; EV 1 may take 5 kW in both, has room
    # for 6 kWh and needs 1. By the end of block 0: at least 4 (EV 0 cannot wait), at most 5 + 5; in all at least 5,
    # at most 5 + 6; from block 1 on: at least 0 (EV 1's need fits in block 0), at most 5 (EV 0 has left).
    ev_i, blk = np.array([0, 1, 1]), np.array([0, 0, 1])
    cap, energy = np.array([5.0, 5.0, 5.0]), np.ones(3)
    spans, low, high, block_cap = envelope(ev_i, blk, cap, energy, np.array([4.0, 1.0]), np.array([5.0, 6.0]), 2)
    assert spans.tolist() == [[0, 0], [0, 1], [1, 1]]
    np.testing.assert_allclose(low, [4.0, 5.0, 0.0])
    np.testing.assert_allclose(high, [10.0, 11.0, 5.0])
    np.testing.assert_allclose(block_cap, [10.0, 5.0])


def test_the_envelope_keeps_the_energy_of_an_ev_that_leaves_out_of_the_hours_after_it() -> None:
    # A flat 10 kW curve. EV 0 leaves in an hour with room for 5 kWh, EV 1 stays 10 h with room for 5. Spread evenly,
    # their 10 kWh would be 0.7 kW over the 14 h to midnight; but EV 0's room leaves with it: the plan takes it now
    # (5 kW for the hour) and only EV 1's 5 kWh after, as the per-EV program does.
    rows = [{"departure": NOW + 60, "needed": 0.0, "to_full": 5.0},
            {"departure": NOW + 600, "needed": 0.0, "to_full": 5.0}]
    plans = {}
    for program in PROGRAMS:
        mpc = MPC(margin_steps=0, program=program)
        mpc.reset(CFG, Case.load)
        plans[program] = mpc.plan(_decision(rows, Case.load, np.full(84, 10.0)))
    np.testing.assert_allclose(plans["envelope"], plans["per_ev"], atol=1e-2)
    assert plans["envelope"].min() > 4.9


def test_an_unknown_program_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown program"):
        MPC(program="per-ev")


@pytest.mark.parametrize("case", [Case.load, Case.ramp])
def test_the_envelope_program_takes_the_per_ev_programs_actions_on_a_simulated_fleet(case) -> None:
    cfg = Config(seed=4).with_fleet_size(40)
    runs = {p: simulate(cfg, MPC(program=p), 1, case) for p in PROGRAMS}
    same = np.mean(runs["envelope"].trace["action"] == runs["per_ev"].trace["action"])
    assert same >= 0.95, same
    assert all(d.deadline_misses == 0 for d in runs["envelope"].days)


@pytest.mark.parametrize("case, calls", [(Case.load, 1), (Case.ramp, 1), (Case.pv, 0)])
def test_the_envelope_program_plans_on_the_envelope_when_tracking_only(case, calls, monkeypatch) -> None:
    import common.control.mpc as mpc_module

    seen = []
    real = mpc_module.envelope
    monkeypatch.setattr(mpc_module, "envelope", lambda *a: seen.append(1) or real(*a))
    rows = [{"departure": NOW + 600, "needed": 1.0, "to_full": 30.0} for _ in range(3)]
    for program in PROGRAMS:
        mpc = MPC(program=program)
        mpc.reset(CFG, case)
        mpc.plan(_decision(rows, case, np.full(84, 5.0), signal=np.full(2, 5.0)))
    assert len(seen) == calls  # the per-EV program never reads it; the PV case keeps the per-EV LP


def test_the_pv_plan_counts_what_dispatch_forces_within_the_margin() -> None:
    # No PV ahead; an EV due in 20 min with 20 min of charging at 5 kW to go is critical: dispatch charges it through
    # the control step. The LP plans that draw (from the grid, the target's) instead of leaving it out of the program
    # because its deadline is within the 2-step margin.
    rows = [{"departure": NOW + 20, "needed": 5.0 * 20 / 60, "to_full": 10.0}]
    mpc = MPC()
    mpc.reset(CFG, Case.pv)
    d = _decision(rows, Case.pv, np.zeros(84), signal=np.zeros(2))
    assert d.sets.critical.tolist() == [True]
    np.testing.assert_allclose(mpc.plan(d), [5.0, 5.0], atol=1e-3)
