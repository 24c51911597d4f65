"""The day-ahead purchased curve and the PV plant of a replayed site (docs/design.md §9.7)."""

from __future__ import annotations

from datetime import timedelta

import numpy as np
import pytest

from common.model import dayahead
from common.model.config import Case, parse_config
from common.model.sessions import build_replay, resolve_sessions
from common.sim.simulator import simulated_daily_kwh, simulated_reference
from tests.drivers_data import START, habits
from tests.sessions_data import write_csv


def _cfg(tmp_path, sessions, name="s.csv.gz", **fleet):
    path = write_csv(tmp_path / name, sessions)
    return resolve_sessions(parse_config({"fleet": {"source": "sessions", "sessions_file": str(path),
                                                     "sessions_start": "2020-05-18", **fleet}}))


@pytest.mark.parametrize("profile", ["stay", "at_once"])
def test_no_day_reads_its_own_sessions_or_later(tmp_path, profile):
    sessions = habits(days=21)
    cfg = _cfg(tmp_path, sessions, sessions_profile=profile)  # day 0: Monday 2020-05-18, two weeks before it
    table = build_replay(cfg).history
    curve = [dayahead.day_ahead_profile(cfg, table, d).copy() for d in range(4)]
    assert all(c.sum() > 0 for c in curve)
    # Drop every session that had not left by the start of day 2, and change what day 2 and later hold: days 0–2
    # keep their curves; day 3 reads day 2, which changed.
    cut = START + timedelta(days=16)
    kept = [g for g in sessions if g.departure <= cut]
    later = [g for g in sessions if g.arrival >= cut]
    doubled = kept + later + [g.__class__(g.session_id + "x", g.station.replace("CA-", "CB-"), g.arrival, g.departure,
                                  g.requested, g.declared, g.delivered) for g in later]
    other = _cfg(tmp_path, doubled, "t.csv.gz", sessions_profile=profile)
    t2 = build_replay(other).history
    for d in range(3):
        assert np.array_equal(dayahead.day_ahead_profile(other, t2, d), curve[d]), d
    assert not np.array_equal(dayahead.day_ahead_profile(other, t2, 3), curve[3])


def test_the_curve_buys_what_earlier_days_of_its_kind_took_where_drivers_were(tmp_path):
    sessions = habits(days=21)
    cfg = _cfg(tmp_path, sessions)
    table = build_replay(cfg).history
    step_h = cfg.time.sim_step_min / 60.0
    monday = dayahead.day_ahead_profile(cfg, table, 0)
    saturday = dayahead.day_ahead_profile(cfg, table, 5)
    # Weekdays from the 10 weekdays before (four weeks allowed, two in the file), weekends from the 4 weekend days.
    weekdays = [g for g in sessions if g.arrival.weekday() < 5 and g.arrival < START + timedelta(days=14)]
    taken = sum(min(g.requested, 5.0 * (g.departure - g.arrival).total_seconds() / 3600) for g in weekdays)
    assert monday.sum() * step_h == pytest.approx(taken / 10, rel=0.02)
    assert saturday.sum() * step_h < 0.6 * monday.sum() * step_h  # a quiet weekend buys less
    # Never where nobody was plugged in: drivers arrive from 08:00 and all leave by 18:40.
    hour = np.arange(monday.size) * step_h
    assert np.all(monday[hour < 8.0] == 0) and np.all(monday[hour >= 18.75] == 0)


def test_the_default_for_a_replay_is_the_day_ahead_curve(tmp_path):
    cfg = _cfg(tmp_path, habits(days=21))
    table = build_replay(cfg).history
    _, _, ref = simulated_reference(cfg, Case.load, 0, 2)
    assert np.array_equal(ref[:144], dayahead.day_ahead_profile(cfg, table, 0))
    assert simulated_daily_kwh(cfg) == pytest.approx(dayahead.expected_daily_kwh(cfg, table, 7))
    ramp = dayahead.case_profile(cfg, table, Case.ramp, 0)
    load = dayahead.case_profile(cfg, table, Case.load, 0)
    assert ramp.sum() == pytest.approx(load.sum())  # the same energy, a ramp-down in the drop window
    drop = slice(17 * 6, 21 * 6)
    if load[drop].sum() > 0:
        assert ramp[drop].sum() < load[drop].sum() * 0.5


def test_days_without_history_buy_nothing_and_say_so(tmp_path):
    cfg = _cfg(tmp_path, habits(days=8), sessions_start="2020-05-04")
    table = build_replay(cfg).history
    assert dayahead.no_history(cfg, table, range(3)) == [0]
    assert dayahead.day_ahead_profile(cfg, table, 0).sum() == 0
    assert dayahead.day_ahead_profile(cfg, table, 1).sum() > 0  # Tuesday reads Monday


def test_the_plant_is_sized_to_the_site_at_the_paper_ratio(tmp_path):
    base = parse_config({})
    assert 0.5 < dayahead.paper_pv_ratio() < 1.2  # the paper's 50 kWp against its fleet's charge at work
    small = _cfg(tmp_path, habits(days=21, stations=6))
    big = _cfg(tmp_path, habits(days=21, stations=12), "b.csv.gz")
    assert small.pv.plant_kwp > 0 and big.pv.plant_kwp == pytest.approx(2 * small.pv.plant_kwp, rel=0.2)
    demand = dayahead.site_demand(small, build_replay(small).history)
    per_kwp = __import__("common.model.pv", fromlist=["x"]).expected_daily_kwh_per_kwp(small, range(28))
    assert small.pv.plant_kwp * per_kwp == pytest.approx(dayahead.paper_pv_ratio() * demand.kwh_per_day, rel=0.01)
    set_by_hand = resolve_sessions(parse_config({"fleet": small.fleet.model_dump(mode="json") | {"n_evs": 100},
                                                 "pv": {"plant_kwp": 12.5}}))
    assert set_by_hand.pv.plant_kwp == 12.5  # configurable as kWp
    assert base.pv.plant_kwp is None  # the commute fleet keeps the paper's plant per EV


def test_a_stay_still_plugged_at_midnight_is_not_known_yet(tmp_path):
    sessions = habits(days=21)
    evening = START + timedelta(days=15, hours=20)  # Tuesday 2020-05-19 20:00 (day 1) until Wednesday 10:00
    night = sessions[0].__class__("night", "CA-999", evening, evening + timedelta(hours=14), 30.0,
                                  evening + timedelta(hours=14), 30.0)
    overnight = [*sessions, night]
    cfg = _cfg(tmp_path, overnight)
    table = build_replay(cfg).history
    base = _cfg(tmp_path, sessions, "base.csv.gz")
    base_table = build_replay(base).history
    # Day 2 (Wednesday) is bought at midnight, with the car still plugged: it does not know that stay yet.
    assert np.array_equal(dayahead.day_ahead_profile(cfg, table, 2), dayahead.day_ahead_profile(base, base_table, 2))
    # Day 3 knows it (it left at 10:00 on day 2): its evening on day 1 is bought.
    more = dayahead.day_ahead_profile(cfg, table, 3) - dayahead.day_ahead_profile(base, base_table, 3)
    assert more[20 * 6:].sum() > 0 and np.all(more[: 20 * 6] >= -1e-12)


def test_the_metered_profile_puts_each_stays_energy_at_full_power_from_its_plug_in(tmp_path):
    # One station, a stay of 2–3.5 h a day from about 08:00 asking 8–16 kWh at 5 kW: the meter read 5 kW from the
    # plug-in until the request was in.
    one = habits(days=21, stations=1)
    cfg = _cfg(tmp_path, one)  # the default
    spread = _cfg(tmp_path, one, "spread.csv.gz", sessions_profile="stay")
    assert cfg.fleet.sessions_profile == "at_once" and spread.fleet.sessions_profile == "stay"
    table = build_replay(cfg).history
    metered = dayahead.day_ahead_profile(cfg, table, 0)
    even = dayahead.day_ahead_profile(spread, build_replay(spread).history, 0)
    step_h = cfg.time.sim_step_min / 60.0
    assert metered.sum() * step_h == pytest.approx(even.sum() * step_h)  # the same energy, bought earlier
    assert metered.max() <= 5.0 + 1e-9 and metered.max() > even.max()
    first = np.flatnonzero(metered > 0)[0]
    assert first == np.flatnonzero(even > 0)[0]  # from the first plug-in on, not before anyone is there
    cum_m, cum_e = np.cumsum(metered), np.cumsum(even)
    assert np.all(cum_m >= cum_e - 1e-9) and cum_m[first + 12] > cum_e[first + 12]
    assert cfg.digest() != spread.digest()  # a model trained on one curve is not taken for the other's
    assert parse_config({}).digest() == parse_config({"fleet": {"sessions_profile": "stay"}}).digest()  # commute
