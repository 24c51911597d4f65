"""The oracle: hand-solved and brute-forced tiny instances, integrality, and the bound on every policy."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.model.fleet import Fleet
from common.sim.simulator import simulate
from common.yardstick.oracle import Horizon, OraclePolicy, build_horizon, solve_oracle

CFG = Config()
P, DT = 5.0, 1.0 / 6.0
Q = P * DT  # kWh per whole step
CAP = 10 * Q  # needs in whole steps: no partial step anywhere


def tiny(case: Case, signal, initial, stays, cap: float = CAP) -> Horizon:
    """A hand-made horizon; stays are (ev, start, end, target_kwh, trip_kwh, deadline)."""
    ev, start, end, target, trip, deadline = (np.array(c) for c in zip(*stays, strict=True))
    first = np.ones(ev.size, dtype=bool)
    first[1:] = ev[1:] != ev[:-1]
    return Horizon(config=CFG, case=case, days=1, n_evs=len(initial), n_steps=len(signal), step_min=10, dt_h=DT,
                   capacity_kwh=cap, power_kw=P, signal_kw=np.asarray(signal, float),
                   initial_kwh=np.asarray(initial, float), stay_ev=ev, stay_start=start, stay_end=end,
                   stay_deadline=deadline.astype(bool), stay_target_kwh=target.astype(float),
                   stay_trip_kwh=trip.astype(float), stay_first=first)


def brute_force(h: Horizon, hold: bool = False) -> float:
    """Best reward of any on/off schedule, executed with the simulator's physics, meeting every target."""
    pair_stay, _, pair_k = h.pairs
    best = -np.inf
    for bits in itertools.product((0, 1), repeat=pair_stay.size):
        on = np.array(bits, dtype=bool)
        n = np.bincount(pair_k[on], minlength=h.n_steps)
        if hold and np.any(n[0::2] != n[1::2]):
            continue
        fleet = np.zeros(h.n_steps)
        ok, energy = True, 0.0
        for s in range(h.n_stays):
            energy = h.initial_kwh[h.stay_ev[s]] if h.stay_first[s] else max(0.0, energy - h.stay_trip_kwh[s])
            for j in np.flatnonzero((pair_stay == s) & on):
                e = min(Q, h.capacity_kwh - energy)
                if e < 1e-9:  # a full EV is not in V: it cannot be counted as charging
                    ok = False
                energy += e
                fleet[pair_k[j]] += e / DT
            if not ok or (h.stay_deadline[s] and energy < h.stay_target_kwh[s] - 1e-9):
                ok = False
                break
        if ok:
            r = np.minimum(h.signal_kw, fleet).sum() if h.case is Case.pv else -np.square(h.signal_kw - fleet).sum()
            best = max(best, r)
    return float(best)


def test_pv_lp_charges_in_the_pv_steps() -> None:
    # One EV needing 2 steps, plugged for 6; PV only in steps 2 and 4.
    h = tiny(Case.pv, [0, 0, 5, 0, 5, 0], [CAP - 2 * Q], [(0, 0, 6, CAP, 0.0, True)])
    for on_off in (False, True):
        sol = solve_oracle(CFG, Case.pv, 1, on_off=on_off, horizon=h)
        assert sol.objective == pytest.approx(10.0, abs=1e-6)
        assert sol.reward == pytest.approx(10.0, abs=1e-6)
        np.testing.assert_allclose(sol.fleet_kw, [0, 0, 5, 0, 5, 0], atol=1e-6)
        assert sol.pv_utilisation == pytest.approx(1.0)
        assert not sol.misses


def test_pv_lp_partial_pv_is_split_in_the_continuous_program() -> None:
    # PV of 2.5 kW over 4 steps and a need of 2 steps: continuous soaks all 10 kW·steps, on/off only 5.
    h = tiny(Case.pv, [2.5, 2.5, 2.5, 2.5], [CAP - 2 * Q], [(0, 0, 4, CAP, 0.0, True)])
    assert solve_oracle(CFG, Case.pv, 1, horizon=h).objective == pytest.approx(10.0, abs=1e-6)
    assert solve_oracle(CFG, Case.pv, 1, on_off=True, horizon=h).objective == pytest.approx(5.0, abs=1e-6)


def _three_evs(case: Case, signal) -> Horizon:
    return tiny(case, signal, [CAP - 4 * Q, CAP - 2 * Q, CAP - 2 * Q], [
        (0, 0, 6, CAP, 0.0, True),  # full by step 6: 4 steps
        (1, 0, 2, CAP - Q, 0.0, True),  # a work-like stay: target below full, room for 2
        (1, 4, 6, CAP, 2 * Q, True),  # home: full again after a trip of 2 steps
        (2, 1, 5, CAP, 0.0, True),
    ])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_on_off_matches_brute_force_and_bounds_hold(seed) -> None:
    rng = np.random.default_rng(seed)
    for case in (Case.load, Case.pv):
        signal = rng.uniform(0, 15, 6)
        h = _three_evs(case, signal)
        best = brute_force(h)
        on_off = solve_oracle(CFG, case, 1, on_off=True, horizon=h)
        assert on_off.objective == pytest.approx(best, abs=1e-6)
        assert on_off.reward == pytest.approx(best, abs=1e-6)  # no partial steps here: model = physics
        assert on_off.max_fractionality < 1e-6
        cont = solve_oracle(CFG, case, 1, horizon=h)
        assert cont.objective >= best - 1e-5  # the continuous program relaxes on/off
        held = solve_oracle(CFG, case, 1, on_off=True, hold_control_step=True, horizon=h)
        assert held.objective == pytest.approx(brute_force(h, hold=True), abs=1e-6)
        assert held.objective <= best + 1e-6
        assert np.array_equal(held.n_on[0::2], held.n_on[1::2])


def test_out_of_reach_target_is_a_reported_miss() -> None:
    # Needs 5 steps to full, plugged for 3: both programs charge all 3 and report 2 steps short.
    h = tiny(Case.load, [0.0] * 4, [CAP - 5 * Q], [(0, 0, 3, CAP, 0.0, True), (0, 3, 4, 0.0, Q, False)])
    for on_off in (False, True):
        sol = solve_oracle(CFG, Case.load, 1, on_off=on_off, horizon=h)
        assert len(sol.misses) == 1
        miss = sol.misses[0]
        assert (miss.ev, miss.arrival_step, miss.departure_step) == (0, 0, 3)
        assert miss.shortfall_kwh == pytest.approx(2 * Q)
        np.testing.assert_allclose(sol.fleet_kw[:3], [P] * 3, atol=1e-5)
        assert sol.fleet_kw[3] == pytest.approx(0.0, abs=1e-3)


def test_horizon_is_the_simulators_truth() -> None:
    """Charging every plugged EV at every step in `Fleet` gives exactly the reach the oracle computes."""
    from common.yardstick.oracle import _continuous_reach

    cfg = Config(seed=5).with_fleet_size(20)
    h = build_horizon(cfg, Case.load, 2)
    reach = _continuous_reach(h)
    fleet = Fleet(cfg)
    at_departure = np.full(h.n_stays, np.nan)
    index = {(int(e), int(k)): s for s, (e, k) in enumerate(zip(h.stay_ev, h.stay_end, strict=True))}
    for k in range(h.n_steps):
        fleet.advance_events()
        fleet.charge(np.ones(fleet.n, dtype=bool))
        fleet.tick()
        for i in range(fleet.n):
            s = index.get((i, k + 1))
            if s is not None:
                at_departure[s] = fleet.soc[i] * fleet.capacity
    np.testing.assert_allclose(at_departure, reach, atol=1e-9)
    assert h.stay_deadline.sum() > 0 and np.all(h.stay_len > 0)


def test_real_instance_on_off_is_integral_and_bounded() -> None:
    cfg = Config(seed=2).with_fleet_size(30)
    h = build_horizon(cfg, Case.ramp, 1)
    cont = solve_oracle(cfg, Case.ramp, 1, horizon=h)
    on_off = solve_oracle(cfg, Case.ramp, 1, on_off=True, horizon=h)
    assert on_off.max_fractionality < 1e-6
    assert cont.objective >= on_off.reward - 1e-3  # on/off executed with physics is a feasible schedule
    assert cont.reward == pytest.approx(cont.objective, rel=1e-5, abs=1e-3)
    assert not cont.misses and not on_off.misses
    assert on_off.power_kw.max() <= P + 1e-9 and cont.power_kw.max() <= P + 1e-9


@pytest.mark.parametrize("case", [Case.pv, Case.load, Case.ramp])
def test_no_policy_beats_the_oracle(case) -> None:
    cfg = Config(seed=1).with_fleet_size(40)
    days = 2
    h = build_horizon(cfg, case, days)
    bound = solve_oracle(cfg, case, days, horizon=h)
    tol = 1e-4 * max(1.0, abs(bound.objective))
    on_off = solve_oracle(cfg, case, days, on_off=True, horizon=h)
    assert on_off.reward <= bound.objective + tol
    policies = [make_policy(n) for n in ("uncontrolled", "latest", "random", "greedy")] + [OraclePolicy(on_off)]
    for policy in policies:
        result = simulate(cfg, policy, days, case)
        got = sum(d.reward for d in result.days)
        assert got <= bound.objective + tol, policy.name
        assert sum(d.deadline_misses for d in result.days) == 0
    if case is Case.pv:
        assert 0.9 <= bound.pv_utilisation <= 1.0 + 1e-9


def test_oracle_policy_clips_and_checks_case() -> None:
    cfg = Config(seed=1).with_fleet_size(10)
    sol = solve_oracle(cfg, Case.load, 1, on_off=True)
    policy = OraclePolicy(sol)
    with pytest.raises(ValueError):
        policy.reset(cfg, Case.pv)
    result = simulate(cfg, policy, 1, Case.load)
    t = result.trace
    want = np.clip(sol.control_counts("first"), t["n_min"][0::2], t["n_max"][0::2])
    np.testing.assert_array_equal(t["action"][0::2], want)


def test_the_oracle_refuses_a_horizon_across_a_daylight_saving_switch() -> None:
    from datetime import datetime
    from zoneinfo import ZoneInfo

    from common.model.config import ConfigError, parse_config

    base = Config().with_fleet_size(4).model_dump(mode="json")
    base["time"]["epoch"] = datetime(2020, 10, 31, tzinfo=ZoneInfo("America/Los_Angeles")).isoformat()
    cfg = parse_config(base)
    build_horizon(cfg, Case.load, 1)  # Oct 31: a 24-hour day
    with pytest.raises(ConfigError, match="daylight-saving"):
        build_horizon(cfg, Case.load, 2)  # Nov 1 has 25 hours


def test_the_on_off_bound_is_the_programs_own_and_its_replay_loses_the_partial_step() -> None:
    """One EV 1.5 steps from full, a reference of 5 kW over two steps: the program counts two full steps (no error,
    the bound), the simulator's physics gives 5 then 2.5 kW (the replay's error), and nothing else differs."""
    h = tiny(Case.load, [5.0, 5.0], [CAP - 1.5 * Q], [(0, 0, 2, CAP, 0.0, True)])
    sol = solve_oracle(CFG, Case.load, 1, on_off=True, horizon=h)
    assert sol.objective == pytest.approx(0.0, abs=1e-9) and sol.objective_bound == pytest.approx(0.0, abs=1e-9)
    assert sol.mip_gap == 0.0 and sol.status == "optimal"
    np.testing.assert_allclose(sol.model_fleet_kw, [5.0, 5.0])
    np.testing.assert_allclose(sol.model_reward_per_day, [0.0], atol=1e-9)
    np.testing.assert_allclose(sol.fleet_kw, [5.0, 2.5])
    assert sol.reward == pytest.approx(-6.25)
    loss = sol.replay_loss()
    assert loss == pytest.approx({"steps": 2, "short_steps": 1, "kwh_short": 2.5 * DT, "model_reward": 0.0,
                                  "replay_reward": -6.25, "model_reward_short_steps": 0.0,
                                  "replay_reward_short_steps": -6.25})
    assert solve_oracle(CFG, Case.load, 1, horizon=h).replay_loss() is None  # the continuous program has no replay


def test_the_milp_variants_report_their_gap() -> None:
    h = tiny(Case.load, [5.0, 10.0, 0.0, 5.0], [CAP - 2 * Q, CAP - 2 * Q],
             [(0, 0, 4, CAP, 0.0, True), (1, 0, 4, CAP, 0.0, True)])
    held = solve_oracle(CFG, Case.load, 1, on_off=True, hold_control_step=True, horizon=h)
    free = solve_oracle(CFG, Case.load, 1, on_off=True, horizon=h)
    assert held.status == "optimal" and held.mip_gap is not None and held.mip_gap <= 1e-6
    assert held.objective_bound >= held.objective - 1e-9
    assert held.objective <= free.objective + 1e-9  # holding the count per control step only constrains it
    assert held.model_reward_per_day.sum() == pytest.approx(held.objective, abs=1e-9)
