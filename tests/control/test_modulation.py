"""Heterogeneous and modulating chargers (docs/design.md §3.4, §9.3): dispatch in priority order at each EV's max
power, the modulating marginal EV taking what is left of the target; the paper's fleet unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from common.control.dispatch import commanded_kw, dispatch, predicted_fleet_kw
from common.control.registry import make_policy
from common.control.state import fleet_sets
from common.model.config import Case, Config
from common.model.fleet import Fleet, draw_chargers
from common.sim.simulator import simulate
from tests.conftest import make_view

MIXED = [dict(share=0.3, max_power_kw=3.7, min_power_kw=1.4), dict(share=0.3, max_power_kw=7.4, min_power_kw=1.4),
         dict(share=0.25, max_power_kw=11.0, min_power_kw=4.1), dict(share=0.15, max_power_kw=22.0, min_power_kw=4.1)]


def mixed(modulating: bool, n: int = 20, seed: int = 1) -> Config:
    kinds = [k | {"modulating": modulating} for k in MIXED]
    return Config.model_validate({"seed": seed, "fleet": {"n_evs": n, "chargers": kinds}})


def _view(powers, modulating, mins=None, departures=None):
    n = len(powers)
    view = make_view([{"departure": (departures or [600 + 100 * i for i in range(n)])[i], "needed": 20.0,
                       "to_full": 30.0, "power": p} for i, p in enumerate(powers)])
    view.modulating[:] = modulating
    view.min_power_kw[:] = mins if mins is not None else 0.0
    return view


def test_the_marginal_modulating_ev_takes_the_remainder_within_its_limits():
    view = _view([11.0, 7.4, 7.4], [False, True, True], mins=[0.0, 1.4, 4.1])
    sets = fleet_sets(view, 0, Config())
    assert sets.n_min == 0  # nobody critical
    assert commanded_kw(sets, view, 2, 14.0).tolist() == [11.0, 3.0, 0.0]  # 14 − 11 on the second
    assert commanded_kw(sets, view, 2, 11.5).tolist() == [11.0, 1.4, 0.0]  # never below its minimum
    assert commanded_kw(sets, view, 2, 40.0).tolist() == [11.0, 7.4, 0.0]  # never above its maximum
    assert commanded_kw(sets, view, 3, 22.0).tolist() == pytest.approx([11.0, 7.4, 4.1])
    assert commanded_kw(sets, view, 2, None).tolist() == [11.0, 7.4, 0.0]  # no target: on/off
    assert dispatch(sets, view, 2).tolist() == [True, True, False]  # the count is unchanged
    kw = predicted_fleet_kw(sets, view, 2, 10, target_kw=14.0)
    assert kw[2].tolist() == pytest.approx([14.0, 14.0]) and kw[1].tolist() == [11.0, 11.0]
    assert kw[3].tolist() == pytest.approx([18.4 + 4.1] * 2)  # 22 − 18.4 = 3.6 is below its minimum


def test_a_critical_marginal_ev_charges_at_full_power():
    view = _view([5.0, 7.4], [False, True], departures=[600, 180])  # the modulating one leaves soon: critical
    sets = fleet_sets(view, 0, Config())
    assert sets.critical.tolist() == [False, True]
    assert commanded_kw(sets, view, 1, 2.0).tolist() == [0.0, 7.4]


def test_on_off_stations_predict_and_command_as_before():
    view = _view([5.0] * 4, [False] * 4)
    sets = fleet_sets(view, 0, Config())
    order_kw = predicted_fleet_kw(sets, view, 2, 10, target_kw=7.0)
    assert np.array_equal(order_kw, predicted_fleet_kw(sets, view, 2, 10))
    assert np.array_equal(order_kw[:, 0], [0.0, 5.0, 10.0, 15.0, 20.0])
    assert commanded_kw(sets, view, 3, 7.0).tolist() == [5.0, 5.0, 5.0, 0.0]


def test_a_mixed_fleet_draws_its_stations_by_share_and_a_smaller_fleet_is_a_prefix():
    big, small = draw_chargers(mixed(True, 2000)), draw_chargers(mixed(True, 100))
    for a, b in zip(big, small, strict=True):
        assert np.array_equal(a[:100], b)
    kinds, counts = np.unique(big[0], return_counts=True)
    assert kinds.tolist() == [3.7, 7.4, 11.0, 22.0]
    assert counts / 2000 == pytest.approx([0.3, 0.3, 0.25, 0.15], abs=0.03)
    assert big[2].all() and not draw_chargers(Config())[2].any()
    assert np.all(draw_chargers(Config())[0] == 5.0)


def test_stations_follow_the_limit_only_where_they_modulate():
    cfg = mixed(True, 40)
    fleet = Fleet(cfg)
    fleet.advance_events()
    room = (1.0 - fleet.soc) * fleet.capacity
    kw = fleet.charge(np.ones(fleet.n, dtype=bool), np.full(fleet.n, 2.0))
    want = np.minimum(np.clip(2.0, fleet.min_power_kw, fleet.max_power_kw) * fleet.dt_h, room) / fleet.dt_h
    np.testing.assert_allclose(fleet.power_kw, np.where(want * fleet.dt_h < 1e-6, 0.0, want))
    assert kw == pytest.approx(fleet.power_kw.sum())
    onoff = Fleet(mixed(False, 40))
    onoff.advance_events()
    room = (1.0 - onoff.soc) * onoff.capacity
    onoff.charge(np.ones(onoff.n, dtype=bool), np.full(onoff.n, 2.0))  # the limit is ignored: on at max
    roomy = onoff.plugged & (room > onoff.max_power_kw * onoff.dt_h)
    assert roomy.sum() > 10 and np.array_equal(onoff.power_kw[roomy], onoff.max_power_kw[roomy])


def test_modulation_lets_greedy_land_between_on_off_levels():
    """The same mixed fleet (3.7–22 kW) and purchased curve: greedy's tracking error with modulating stations
    is well below the on/off one's, and nobody misses a deadline either way."""
    runs = {m: simulate(mixed(m), make_policy("greedy"), 2, Case.load) for m in (False, True)}
    rmse = {m: float(np.mean([d.tracking_rmse_kw for d in r.days])) for m, r in runs.items()}
    assert rmse[True] < 0.6 * rmse[False]
    assert all(d.deadline_misses == 0 for r in runs.values() for d in r.days)
