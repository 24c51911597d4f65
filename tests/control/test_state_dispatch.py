"""State features, sets and dispatch on a small fleet computed by hand (docs/design.md §3–4)."""

from __future__ import annotations

import numpy as np
import pytest

from common.control.dispatch import (
    InfeasibleActionError,
    dispatch,
    feasible_actions,
    predicted_fleet_kw,
    priority_order,
)
from common.control.state import PVHistory, build_state, feature_names, fleet_sets, whole_steps_min
from common.model.config import Case
from tests.conftest import make_view

NOW = 600  # 10:00 on day 0; δs = 10 min, δc = 20 min, 5 kW → 0.8333 kWh per step

# slot: departure (abs min), energy to target, energy to full, plugged
HAND = [
    dict(departure=720, needed=1.0, to_full=2.0),  # A: t_a 120, t_r 20, laxity 100
    dict(departure=640, needed=2.5, to_full=2.5),  # B: t_a 40, t_r 30, laxity 10 → critical
    dict(departure=900, needed=0.0, to_full=0.5),  # C: at target, can still charge
    dict(departure=800, needed=0.0, to_full=0.0),  # D: full
    dict(departure=500, needed=1.0, to_full=4.0, plugged=False),  # E: on the road
    dict(departure=630, needed=4.0, to_full=4.0),  # F: t_a 30, t_r 50, laxity −20 → critical, infeasible
]


def test_whole_steps_rounds_up_but_not_float_noise() -> None:
    e = np.array([0.0, 0.1, 5 / 6, 5 / 6 + 1e-12, 0.84, 2.5])
    p = np.full(e.size, 5.0)
    assert whole_steps_min(e, p, 10).tolist() == [0, 10, 10, 10, 20, 30]


def test_sets_on_hand_fleet(config) -> None:
    view = make_view(HAND)
    s = fleet_sets(view, NOW, config)
    assert s.can_charge.tolist() == [True, True, True, False, False, True]
    assert s.critical.tolist() == [False, True, False, False, False, True]
    assert s.available_min[[0, 1, 5]].tolist() == [120, 40, 30]
    assert s.required_min[[0, 1, 2, 5]].tolist() == [20, 30, 0, 50]
    assert s.laxity_min[[0, 1, 2, 5]].tolist() == [100, 10, 300, -20]
    assert (s.n_min, s.n_max) == (2, 4)
    assert feasible_actions(s.n_min, s.n_max).tolist() == [2, 3, 4]


def test_state_features_on_hand_fleet(config) -> None:
    view = make_view(HAND)
    s = fleet_sets(view, NOW, config)
    x = build_state(view, s, config, Case.load)
    assert feature_names(Case.load) == ("t", "n_min", "n_max", "T", "Fr_ave", "Fr_2", "Fr_5", "Fr_10")
    # T: time to full of every EV, the one on the road by its last report: 30+30+10+0+50+50.
    # Fr: A 100/120, B 10/40, F −20/30, others 1; sorted [−2/3, 1/4, 5/6, 1, 1, 1].
    fr = [-2 / 3, 0.25, 5 / 6, 1, 1, 1]
    gap = fr[1] - fr[0]
    expected = [600, 2, 4, 170, sum(fr) / 6, fr[0] + 0.1 * gap, fr[0] + 0.25 * gap, fr[0] + 0.5 * gap]
    np.testing.assert_allclose(x, expected, rtol=1e-12)
    assert expected[4] == pytest.approx(0.5694444444)


def test_state_minute_of_day_wraps(config) -> None:
    view = make_view([dict(departure=1440 * 3 + 700, needed=0.0, to_full=1.0)])
    x = build_state(view, fleet_sets(view, 1440 * 3 + 600, config), config, Case.load)
    assert x[0] == 600


def test_pv_features(config) -> None:
    view = make_view(HAND)
    s = fleet_sets(view, NOW, config)
    pv = PVHistory(config)
    for kw in [100.0, 6.0, 12.0, 18.0, 24.0, 30.0, 36.0]:  # 7 samples: only the last 6 are the past hour
        pv.push(kw)
    x = build_state(view, s, config, Case.pv, pv, forecast_class=2)
    assert feature_names(Case.pv)[-2:] == ("I1", "I2")
    assert x[-2] == pytest.approx((6 + 12 + 18 + 24 + 30 + 36) / 6)
    assert x[-1] == 2
    with pytest.raises(ValueError):
        build_state(view, s, config, Case.pv)


def test_dispatch_picks_exactly_the_least_laxity(config) -> None:
    view = make_view(HAND)
    s = fleet_sets(view, NOW, config)
    assert priority_order(s, view).tolist() == [5, 1, 0, 2]
    for a, chosen in [(2, {1, 5}), (3, {0, 1, 5}), (4, {0, 1, 2, 5})]:
        on = dispatch(s, view, a)
        assert set(np.flatnonzero(on)) == chosen
    for bad in (0, 1, 5):
        with pytest.raises(InfeasibleActionError):
            dispatch(s, view, bad)


def test_dispatch_critical_first_even_when_a_full_enough_ev_has_less_laxity(config) -> None:
    # X is at its target and leaves in 10 min (laxity 10); Y must charge (laxity 20): Y first.
    view = make_view([dict(departure=NOW + 10, needed=0.0, to_full=1.0),
                      dict(departure=NOW + 40, needed=1.6, to_full=3.0)])
    s = fleet_sets(view, NOW, config)
    assert s.critical.tolist() == [False, True]
    assert np.flatnonzero(dispatch(s, view, 1)).tolist() == [1]


def test_dispatch_ties_by_id(config) -> None:
    rows = [dict(departure=NOW + 200, needed=1.0, to_full=1.0) for _ in range(4)]
    view = make_view(rows)
    s = fleet_sets(view, NOW, config)
    assert np.flatnonzero(dispatch(s, view, 2)).tolist() == [0, 1]
    view.tie_rank = np.array([3, 2, 1, 0])  # ids in reverse slot order
    assert np.flatnonzero(dispatch(s, view, 2)).tolist() == [2, 3]


def test_nothing_to_charge_gives_zero_only(config) -> None:
    view = make_view([dict(departure=NOW + 100, to_full=0.0), dict(plugged=False, to_full=3.0)])
    s = fleet_sets(view, NOW, config)
    assert (s.n_min, s.n_max) == (0, 0)
    assert feasible_actions(0, 0).tolist() == [0]
    assert not dispatch(s, view, 0).any()


def test_predicted_power_accounts_for_filling_up_and_leaving(config) -> None:
    view = make_view([
        dict(departure=NOW + 100, needed=0.0, to_full=0.5),  # fills within the first step
        dict(departure=NOW + 10, needed=0.0, to_full=3.0),  # leaves after the first step
        dict(departure=NOW + 300, needed=0.0, to_full=3.0),
    ])
    s = fleet_sets(view, NOW, config)
    kw = predicted_fleet_kw(s, view, steps=2, step_min=10)
    order = priority_order(s, view).tolist()
    assert order == [1, 0, 2]  # laxity 10, 100, 300
    np.testing.assert_allclose(kw, [[0, 0], [5, 0], [8, 0], [13, 5]])


def test_the_pv_forecast_feature_is_the_clear_sky_rest_at_the_forecast_class() -> None:
    """`forecast_rest_kwh`: the plant's clear-sky energy until midnight times the day's forecast class's clear-sky
    index (the MPC's forecast, docs/design.md §4.1); it moves with the class, `clear_sky_rest_kwh` does not."""
    from common.control.state import all_feature_names
    from common.model.config import Case, Config
    from common.sim.simulator import FleetSim

    cfg = Config(seed=1).with_fleet_size(6)  # its first three days' forecast classes: 3, 2, 1
    names = all_feature_names(Case.pv)
    sim = FleetSim(cfg, Case.pv)
    d = sim.reset()
    seen = set()
    for _ in range(3 * 72):
        state = dict(zip(names, d.state, strict=True))
        cls = sim.control.forecast_class
        index = cfg.pv.class_clear_sky_index[int(cls) - 1]
        assert state["forecast_rest_kwh"] == pytest.approx(state["clear_sky_rest_kwh"] * index, rel=1e-12, abs=1e-12)
        seen.add(cls)
        d, _, _ = sim.step(d.n_max)
    assert seen == {1, 2, 3} and len(names) == len(d.state)


def test_the_forecast_is_optional_and_the_feature_study_can_add_it() -> None:
    """In the state, not in evfleet's default inputs (models trained before read what they read); the study's
    `with_forecast` variant is the default set plus it, in the state's order."""
    import importlib.util
    from pathlib import Path

    from common.control.state import OPTIONAL_FEATURES, all_feature_names
    from common.learn.fqi import FittedQIteration
    from common.model.config import Case

    default = FittedQIteration().feature_names(Case.pv)
    assert "forecast_rest_kwh" in all_feature_names(Case.pv) and not set(OPTIONAL_FEATURES) & set(default)
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_features.py"
    spec = importlib.util.spec_from_file_location("bench_features", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    params, _ = bench.variant_params("with_forecast", Case.pv, {})
    names = params["features"]
    assert [n for n in names if n != "forecast_rest_kwh"] == list(default) and "forecast_rest_kwh" in names
    assert FittedQIteration(features=names).feature_names(Case.pv) == names
    assert bench.variant_params("with_forecast", Case.load, {})[0] is None
