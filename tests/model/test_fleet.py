"""The fleet model: commute, energy conservation, deadlines, seeding (docs/design.md §3)."""

from __future__ import annotations

import numpy as np
import pytest

from common.control.registry import make_policy, policy_names
from common.model.commute import draw_day, draw_ev_params, initial_soc, work_target_soc
from common.model.config import MINUTES_PER_DAY, Case, Config, parse_config
from common.model.fleet import HOME, TO_WORK, Fleet
from common.sim.simulator import FleetSim, simulate

BASELINES = ["uncontrolled", "latest", "random", "greedy"]


def test_paper_defaults() -> None:
    c = Config()
    assert (c.fleet.n_evs, c.fleet.battery_kwh, c.fleet.charge_power_kw) == (100, 16.67, 5.0)
    assert (c.time.sim_step_min, c.time.control_step_min) == (10, 20)
    assert (c.time.steps_per_day, c.time.controls_per_day) == (144, 72)
    assert set(policy_names()) >= set(BASELINES)


def test_a_full_step_adds_five_percent_and_empty_to_full_takes_200_minutes() -> None:
    cfg = Config()
    fleet = Fleet(cfg.with_fleet_size(1))
    fleet.location[:] = HOME
    fleet.soc[:] = 0.0
    fleet.charge(np.ones(1, bool))
    assert fleet.soc[0] == pytest.approx(0.05, abs=1e-4)
    steps = 1
    while fleet.soc[0] < 1.0 - 1e-3:  # the 21st step only tops up the last 0.02%
        fleet.charge(np.ones(1, bool))
        steps += 1
    assert steps * cfg.time.sim_step_min == 200


def test_commute_events_ordered_and_on_grid(config) -> None:
    p = draw_ev_params(config)
    for day in range(5):
        s = draw_day(config, p, day)
        start = day * MINUTES_PER_DAY
        assert np.all(start < s.home_departure)
        assert np.all(s.home_departure < s.work_arrival)
        assert np.all(s.work_arrival < s.work_departure)
        assert np.all(s.work_departure < s.home_arrival)
        assert np.all(s.home_arrival < start + MINUTES_PER_DAY)
        for t in (s.home_departure, s.work_arrival, s.work_departure, s.home_arrival):
            assert np.all(t % 10 == 0)
        assert np.all(s.to_work_kwh > 0) and np.all(s.to_home_kwh > 0)
    assert np.all((p.trip_steps * 10 >= 15) & (p.trip_steps * 10 <= 60))
    assert np.all((p.trip_kwh >= 1.5) & (p.trip_kwh <= 4.5))


def test_commute_statistics_match_design() -> None:
    cfg = Config(seed=3).with_fleet_size(5000)
    p = draw_ev_params(cfg)
    assert p.home_departure_mean_min.mean() / 60 == pytest.approx(7.5, abs=0.05)
    assert p.home_departure_mean_min.std() / 60 == pytest.approx(0.75, abs=0.05)
    assert p.work_departure_mean_min.mean() / 60 == pytest.approx(17.0, abs=0.05)
    s = draw_day(cfg, p, 4)
    daily = (s.home_departure - 4 * MINUTES_PER_DAY) - p.home_departure_mean_min
    assert daily.std() / 60 == pytest.approx(0.25, abs=0.03)  # plus rounding to the 10-min grid
    factor = s.to_work_kwh / p.trip_kwh
    assert factor.mean() == pytest.approx(1.0, abs=0.01) and factor.std() == pytest.approx(0.1, abs=0.01)
    assert p.expected_daily_kwh == pytest.approx(2 * p.trip_kwh.sum())
    target = work_target_soc(cfg, p)
    np.testing.assert_allclose(target, np.minimum(1, p.trip_kwh / 16.67 + 0.10))


def test_ev_draws_do_not_depend_on_fleet_size() -> None:
    small, big = Config(seed=5).with_fleet_size(10), Config(seed=5).with_fleet_size(25)
    ps, pb = draw_ev_params(small), draw_ev_params(big)
    np.testing.assert_array_equal(ps.trip_kwh, pb.trip_kwh[:10])
    np.testing.assert_array_equal(ps.home_departure_mean_min, pb.home_departure_mean_min[:10])
    ds, db = draw_day(small, ps, 3), draw_day(big, pb, 3)
    np.testing.assert_array_equal(ds.work_departure, db.work_departure[:10])
    np.testing.assert_array_equal(ds.to_home_kwh, db.to_home_kwh[:10])
    np.testing.assert_array_equal(initial_soc(small, ps), initial_soc(big, pb)[:10])


def test_seeds_give_different_fleets() -> None:
    a, b = draw_ev_params(Config(seed=1)), draw_ev_params(Config(seed=2))
    assert not np.array_equal(a.trip_kwh, b.trip_kwh)
    c = Config(seed=1)
    assert not np.array_equal(draw_day(c, a, 0).home_departure, draw_day(c, a, 1).home_departure)


def test_charging_adds_power_times_dt_clipped_at_full(config) -> None:
    fleet = Fleet(config.with_fleet_size(4))
    fleet.location[:] = HOME
    fleet.soc[:] = [0.10, 0.98, 1.0, 0.50]
    on = np.array([True, True, True, False])
    before = fleet.soc.copy()
    kw = fleet.charge(on)
    into = (fleet.soc - before) * fleet.capacity
    np.testing.assert_allclose(into, [5 / 6, 0.02 * 16.67, 0.0, 0.0])
    assert kw == pytest.approx(into.sum() / (10 / 60))
    np.testing.assert_allclose(fleet.power_kw * (10 / 60), into)
    assert fleet.soc.max() <= 1.0
    fleet.location[0] = TO_WORK  # on the road: cannot charge
    fleet.charge(np.ones(4, bool))
    assert fleet.power_kw.tolist() == [0.0, 0.0, 0.0, 5.0]


@pytest.mark.parametrize("policy", BASELINES)
def test_energy_conservation_over_days(policy) -> None:
    cfg = Config(seed=11).with_fleet_size(40)
    sim = FleetSim(cfg, Case.load)
    pol = make_policy(policy)
    pol.reset(cfg, Case.load)
    d = sim.reset()
    soc0 = sim.fleet.soc.copy()
    days = 3
    for _ in range(days * cfg.time.controls_per_day):
        d, _, _ = sim.step(pol.act(d))
    charged = sum(t["fleet_kw"].sum() for t in sim.traces) * (10 / 60)
    driven = sum(
        (s.to_work_kwh + s.to_home_kwh).sum() for s in (draw_day(cfg, sim.fleet.params, k) for k in range(days))
    )
    stored = (sim.fleet.soc - soc0).sum() * cfg.fleet.battery_kwh
    assert charged == pytest.approx(driven + stored, rel=1e-9)
    assert sum(x.energy_kwh for x in sim.days) == pytest.approx(charged)
    assert sim.fleet.soc.max() <= 1.0 + 1e-12 and sim.fleet.soc.min() >= 0.0


@pytest.mark.parametrize("case", list(Case))
@pytest.mark.parametrize("policy", BASELINES)
def test_no_deadline_miss_when_feasible(case, policy) -> None:
    r = simulate(Config(seed=2), make_policy(policy), 3, case)
    assert all(d.departures == 200 for d in r.days)  # 100 EVs leave home and work every day
    assert sum(d.deadline_misses for d in r.days) == 0
    assert sum(d.shortfall_kwh for d in r.days) == 0.0


def _infeasible_config() -> Config:
    # Work target is 100%, and the stay at work is a single 10-min step: nobody can make it.
    data = Config(seed=4).model_dump(mode="json")
    data["fleet"]["n_evs"] = 20
    data["commute"] |= dict(home_departure_mean_h=7.0, work_departure_mean_h=7.1, home_departure_sd_h=0,
                            work_departure_sd_h=0, daily_sd_h=0, work_target_margin=1.0)
    return parse_config(data)


@pytest.mark.parametrize("policy", BASELINES)
def test_infeasible_stays_are_counted_as_misses(policy) -> None:
    cfg = _infeasible_config()
    r = simulate(cfg, make_policy(policy), 2, Case.load)
    for d in r.days:
        assert d.departures == 40
        assert d.deadline_misses == 20  # every work stay, no home stay
        assert d.shortfall_kwh > 0
    # critical EVs charged the whole time they could: forced every step at work
    assert all(d.forced >= 20 for d in r.days)
