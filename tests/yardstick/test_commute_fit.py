"""`evfleet calibrate --sessions FILE --fit` (docs/design.md §9.6): the commute fitted to recorded commuters, and
the declared-vs-real departure error it adds to the commute (default 0: the paper's punctual drivers)."""

from __future__ import annotations

import tomllib
from datetime import datetime, timedelta

import numpy as np
import pytest

from common.control.registry import make_policy
from common.model.commute import draw_day, draw_ev_params
from common.model.config import Config, parse_config
from common.model.fleet import Fleet
from common.sim.simulator import simulate
from common.yardstick.calibration import fit_commute
from common.yardstick.run import evaluate_policies
from services.cli import main
from tests.sessions_data import LA, Gen, write_csv, write_json


def _commuters(n: int = 10) -> list[Gen]:
    """Weekday commuters at 09:00–17:00 who declared 16:00, and a midday visitor the fit leaves out."""
    out = []
    for i in range(n):
        day = datetime(2020, 5, 4, tzinfo=LA) + timedelta(days=i % 5)
        out.append(Gen(f"c{i}", f"CA-{i}", day.replace(hour=9), day.replace(hour=17), 10.0, day.replace(hour=16), 8.0))
    day = datetime(2020, 5, 4, tzinfo=LA)
    out.append(Gen("v", "CA-99", day.replace(hour=13), day.replace(hour=14), 5.0, day.replace(hour=14), 2.0))
    return out


def test_fit_recovers_known_commuters(tmp_path):
    path = write_json(tmp_path / "c.json", _commuters())
    fit = fit_commute(Config(), path)
    f = fit["fitted"]
    assert fit["commuter_sessions"] == 10  # the visitor is not a commuter
    assert f["home_departure_mean_h"] == pytest.approx(9.0 - 37.5 / 60, abs=1e-3)  # arrival less the mean trip
    assert f["work_departure_mean_h"] == pytest.approx(17.0) and f["work_departure_sd_h"] == 0.0
    assert f["home_departure_sd_h"] == 0.0  # no spread left once the trips' and the daily spread are taken
    assert (f["declared_error_mean_h"], f["declared_error_sd_h"]) == (pytest.approx(1.0), 0.0)
    assert fit["default"]["declared_error_mean_h"] == 0.0 and fit["default"]["home_departure_mean_h"] == 7.5
    snippet = tomllib.loads(fit["snippet"])
    assert snippet["commute"] == f and fit["config"].commute.declared_error_mean_h == pytest.approx(1.0)


def test_too_few_commuters_is_an_error(tmp_path):
    path = write_csv(tmp_path / "c.csv", _commuters(1), gz=False)
    with pytest.raises(ValueError, match="fewer than 2 commuter sessions"):
        fit_commute(Config(), path)


def test_calibrate_fit_writes_a_snippet_the_config_accepts(tmp_path, capsys):
    path = write_csv(tmp_path / "c.csv.gz", _commuters())
    with pytest.raises(SystemExit) as info:
        main(["calibrate", "--sessions", str(path), "--fit", "--days", "3", "--out", str(tmp_path / "cal")])
    assert info.value.code == 0
    text = (tmp_path / "cal" / "commute_fit.toml").read_text()
    cfg = parse_config(tomllib.loads(text))
    assert cfg.commute.work_departure_mean_h == pytest.approx(17.0)
    assert "fitted" in capsys.readouterr().out


def test_declared_error_changes_only_what_drivers_declare():
    base = Config().with_fleet_size(30)
    data = base.model_dump(mode="json")
    data["commute"] |= {"declared_error_mean_h": 1.0, "declared_error_sd_h": 1.0}
    cfg = parse_config(data)
    assert base.digest() == Config().with_fleet_size(30).digest() and cfg.digest() != base.digest()
    a, b = draw_day(base, draw_ev_params(base), 1), draw_day(cfg, draw_ev_params(cfg), 1)
    assert np.array_equal(a.work_departure, b.work_departure) and a.work_declared is None
    assert np.all(b.work_declared > b.work_arrival) and np.mean(b.work_departure - b.work_declared) > 30
    # Real drivers: with nothing charged, some leave before what they declared, short of their target — the
    # driver's (left early), not the controller's miss; punctual ones never do.
    for config, early in ((cfg, True), (base, False)):
        fleet = Fleet(config)
        left = misses = 0
        for _ in range(2 * 144):
            d, _ = fleet.advance_events()
            left, misses = left + d.left_early, misses + d.misses
            fleet.tick()
        assert (left > 0) is early and misses > 0
    res = simulate(cfg, make_policy("latest"), 3, "load")
    assert sum(d.departures for d in res.days) == sum(d.departures for d in simulate(
        base, make_policy("latest"), 3, "load").days)
    # The oracle stays a bound: an early leaver has no target in its program.
    ev = evaluate_policies(cfg, "load", 1, baselines=("greedy", "latest"), on_off=False)
    assert not ev.bound_violations


def test_the_caltech_commute_example_gives_the_simulated_fleet_early_leavers():
    """examples/commute_caltech.toml (`calibrate --fit` on the bundled file): training on simulated days sees
    early leavers (docs/design.md §9.7)."""
    from pathlib import Path

    from common.model.config import load_config

    cfg = load_config(Path(__file__).parents[2] / "examples" / "commute_caltech.toml").with_fleet_size(40)
    assert cfg.commute.declared_error_sd_h > 1.0
    fleet = Fleet(cfg)
    left = 0
    for _ in range(2 * 144):
        d, _ = fleet.advance_events()
        left += d.left_early
        fleet.tick()
    assert left > 5
