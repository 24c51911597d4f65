"""A driver model that knows the real departures: the bound of what predictions are worth (docs/design.md §9.7)."""

from __future__ import annotations

import numpy as np

from common.control.beliefs import stay_facts
from common.control.registry import make_policy
from common.learn.drivers import fit_site_model
from common.model.config import Case
from common.model.sessions import build_replay
from common.yardstick.hindsight import KnownStays
from common.yardstick.oracle import solve_oracle
from common.yardstick.run import run_policy
from common.yardstick.sessions import horizon_for, oracle_drivers
from tests.drivers_data import greedy_week, habits_config


def test_its_quantiles_are_the_real_stays_and_ranking_only_keeps_the_declared_above_the_median(tmp_path):
    cfg = habits_config(tmp_path, start="2020-05-18", drivers={"max_iter": 20})
    table = build_replay(cfg).history
    model = fit_site_model(cfg, table, 0.0, ("stay_h",))
    facts = stay_facts(cfg.time.calendar(), table.arrive_min, table.declared_min, table.request_kwh,
                       table.station_id, table.user_id)
    real = (table.depart_min - table.arrive_min) / 60.0
    known = KnownStays(table, model).stay_quantiles(facts)
    assert known.shape == (table.n, len(model.levels)) and np.allclose(known, real[:, None])
    who = KnownStays(table, model, who_only=True).stay_quantiles(facts)
    low = np.asarray(model.levels) <= 0.5
    assert np.allclose(who[:, low], real[:, None])
    assert np.allclose(who[:, ~low], np.maximum(real, facts.declared_h)[:, None])
    other = KnownStays(table.take(np.arange(3)), model)
    assert np.allclose(other.stay_quantiles(facts)[3:], facts.declared_h[3:, None]) and other.unknown == table.n - 3


def test_planning_with_the_real_departures_serves_early_leavers_better_than_the_fitted_model(tmp_path):
    cfg = habits_config(tmp_path, start="2020-05-18", drivers={"max_iter": 20, "quantile": 0.5})
    table = build_replay(cfg).history
    model = fit_site_model(cfg, table, 0.0, ("stay_h",))
    perfect = KnownStays(table.take(np.flatnonzero(table.replayed)), model)
    declared, _ = greedy_week(cfg, None)
    fitted, _ = greedy_week(cfg, model)
    best, misses = greedy_week(cfg, perfect)
    assert perfect.unknown == 0  # every replayed stay was found by its station and plug-in minute
    assert declared["left_early_kwh"] > 50
    assert best["left_early_kwh"] <= fitted["left_early_kwh"] < declared["left_early_kwh"]
    assert best["controller_kwh"] == 0 and misses == 0


def test_the_oracle_serving_early_leavers_gives_each_what_charging_at_once_gives_at_a_tracking_cost(tmp_path):
    cfg = habits_config(tmp_path, start="2020-05-18")
    days = 3
    plain = solve_oracle(cfg, Case.load, days, on_off=True, horizon=horizon_for(cfg, Case.load, days))
    serving = solve_oracle(cfg, Case.load, days, on_off=True,
                           horizon=horizon_for(cfg, Case.load, days, early_targets=True))
    at_once = run_policy(cfg, Case.load, make_policy("uncontrolled"), days, "u", False, warmup_days=0).drivers
    left_plain = oracle_drivers(plain, cfg, 0)["left_early_kwh"]
    left_serving = oracle_drivers(serving, cfg, 0)["left_early_kwh"]
    assert left_plain > 10  # the plain oracle owes early leavers nothing, and leaves them short
    assert left_serving <= at_once["left_early_kwh"] + 0.5  # the floor: what charging at once leaves them
    assert plain.status == serving.status == "optimal"
    assert -serving.reward_per_day.sum() >= -plain.reward_per_day.sum() - 1e-6  # it costs tracking, never less
