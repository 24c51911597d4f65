"""Recorded sessions as the fleet (docs/design.md §9.6): both file formats, malformed rows, the replay's physics
and the real-driver figures."""

from __future__ import annotations

from datetime import datetime, timedelta
from itertools import pairwise

import numpy as np
import pytest

from common.control.registry import make_policy
from common.model.bundled import CALTECH_SESSIONS
from common.model.config import ConfigError, parse_config
from common.model.sessions import (
    SessionFleet,
    SessionsError,
    build_replay,
    drivers_summary,
    load_sessions,
    outcomes,
    read_sessions,
    resolve_sessions,
)
from common.sim.simulator import simulate, simulated_daily_kwh, simulated_reference
from tests.sessions_data import LA, Gen, generate, write_csv, write_json

BAD_CSV = [
    ["not a date", "2020-05-04 10:00:00-07:00", "5", "1", "CA-900", "bad-1", "2020-05-04 10:00:00-07:00", "True"],
    ["2020-05-04 10:00:00-07:00", "2020-05-04 09:00:00-07:00", "5", "1", "CA-900", "bad-2",
     "2020-05-04 11:00:00-07:00", "True"],
    ["2020-05-04 10:00:00-07:00", "2020-05-04 11:00:00-07:00", "5", "-1", "CA-900", "bad-3",
     "2020-05-04 11:00:00-07:00", "True"],
    ["2020-05-04 10:00:00-07:00", "2020-05-04 11:00:00-07:00", "5", "1", "", "bad-4", "2020-05-04 11:00:00-07:00",
     "True"],
    ["2020-05-04 10:00:00-07:00", "2020-05-04 11:00:00-07:00", "5", "1", "CA-900", "bad-5",
     "2020-05-04 11:00:00-07:00", "maybe"],
    ["2020-05-04 10:00:00", "2020-05-04 11:00:00-07:00", "5", "1", "CA-900", "bad-6", "2020-05-04 11:00:00-07:00",
     "True"],
]
BAD_REASONS = ["arrival", "departure is not after arrival", "delivered_kwh", "station_id", "claimed", "arrival"]


def _files(tmp_path, sessions=None):
    sessions = sessions if sessions is not None else generate()
    return sessions, write_csv(tmp_path / "s.csv.gz", sessions, BAD_CSV), write_json(
        tmp_path / "s.json", sessions, ["not an object", {"sessionID": "x", "stationID": "CA-1"},
                                        {**_item(sessions[0], "dup"), "kWhDelivered": "lots"}])


def _item(g: Gen, sid: str) -> dict:
    from tests.sessions_data import json_item

    return {**json_item(g), "sessionID": sid}


def test_both_formats_read_the_same_sessions_and_report_bad_rows_by_line(tmp_path):
    sessions, csv_path, json_path = _files(tmp_path)
    a, b = read_sessions(csv_path), read_sessions(json_path)
    assert (a.format, b.format) == ("csv", "json")
    assert len(a.records) == len(b.records) == len(sessions)
    for x, y in zip(a.records, b.records, strict=True):
        assert (x.session_id, x.station_id, x.arrival, x.departure, x.requested_kwh, x.declared_departure) == (
            y.session_id, y.station_id, y.arrival, y.departure, y.requested_kwh, y.declared_departure)
    # Unclaimed sessions: the CSV's filled-in truth is not read, and the JSON has no user input.
    unclaimed = {g.session_id for g in sessions if g.requested is None}
    assert unclaimed and {r.session_id for r in a.records if r.requested_kwh is None} == unclaimed
    first_bad = len(sessions) + 2  # the header is line 1
    assert [p.where for p in a.problems] == [f"line {first_bad + i}" for i in range(len(BAD_CSV))]
    for p, why in zip(a.problems, BAD_REASONS, strict=True):
        assert why in p.reason, p
    assert [p.where for p in b.problems] == [f"item {len(sessions) + i}" for i in range(3)]
    assert "not an object" in b.problems[0].reason and "arrival" in b.problems[1].reason
    assert "delivered_kwh" in b.problems[2].reason
    line = a.report_line()
    assert f"{len(sessions)} sessions" in line and f"{len(BAD_CSV)} skipped" in line and "\n" not in line


def test_duplicates_and_overlaps_are_skipped(tmp_path):
    g = generate(days=1, stations=1)[0]
    dup = Gen(g.session_id, "CA-7", g.arrival, g.departure, 5.0, g.departure, 1.0)
    overlap = Gen("other", g.station, g.arrival + timedelta(minutes=5), g.departure, 5.0, g.departure, 1.0)
    f = read_sessions(write_csv(tmp_path / "d.csv", [g, dup, overlap], gz=False))
    assert [r.session_id for r in f.records] == [g.session_id]
    assert "seen before" in f.problems[0].reason and "overlaps session" in f.problems[1].reason


@pytest.mark.parametrize("content, match", [
    (None, "no usable session"),
    ("a,b\n1,2\n", "missing column"),
    ('{"_items": 3}', "list `_items`"),
    ("{not json", "invalid JSON"),
])
def test_a_file_without_usable_sessions_is_one_line_error(tmp_path, content, match):
    path = tmp_path / "f.csv"
    if content is None:
        write_csv(path, [], BAD_CSV[:2], gz=False)
    else:
        path.write_text(content)
    with pytest.raises(SessionsError, match=match) as info:
        read_sessions(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)
    with pytest.raises(SessionsError, match="cannot read"):
        read_sessions(tmp_path / "missing.csv")


def _config(path, **fleet):
    return resolve_sessions(parse_config({"fleet": {"source": "sessions", "sessions_file": str(path), **fleet}}))


def test_config_needs_a_file_and_resolves_fleet_and_epoch(tmp_path):
    with pytest.raises(ConfigError, match="sessions_file"):
        parse_config({"fleet": {"source": "sessions"}})
    _, csv_path, _ = _files(tmp_path)
    cfg = _config(csv_path)
    assert cfg.fleet.n_evs == 6 and cfg.time.local_epoch() == datetime(2020, 5, 4, tzinfo=LA)
    assert resolve_sessions(cfg) == cfg  # idempotent
    later = _config(csv_path, sessions_start="2020-05-05")
    assert later.time.local_epoch() == datetime(2020, 5, 5, tzinfo=LA) and later.digest() != cfg.digest()
    assert parse_config({}).digest() == parse_config({"fleet": {"source": "commute"}}).digest()


def test_replay_grid_defaults_and_daily_energy(tmp_path):
    sessions, csv_path, _ = _files(tmp_path)
    cfg = _config(csv_path, sessions_default_kwh=7.0, station_power_kw={"CA-101": 11.0})
    r = build_replay(cfg)
    assert r.n_sessions == len(sessions)
    assert np.all(r.arrive_min % 10 == 0) and np.all(r.depart_min > r.arrive_min)
    assert np.all(r.declared_min > r.arrive_min)
    same = r.slot[1:] == r.slot[:-1]  # a station is free for a step at least between two cars
    assert np.all(r.arrive_min[1:][same] >= r.depart_min[:-1][same] + 10)
    back_to_back = [(a, b) for a, b in pairwise(sessions)
                    if a.station == b.station and a.departure == b.arrival]
    assert back_to_back  # the generated file has such pairs
    by_id = {g.session_id: g for g in sessions}
    for i, sid in enumerate(r.session_id):
        g = by_id[sid]
        if g.requested is None:  # the site's defaults, flagged
            assert r.assumed[i] and r.request_kwh[i] == 7.0
            assert r.declared_min[i] == r.arrive_min[i] + 8 * 60
        else:
            assert not r.assumed[i] and r.request_kwh[i] == g.requested
            assert abs(r.declared_min[i] - (g.declared - datetime(2020, 5, 4, tzinfo=LA)).total_seconds() / 60) <= 5
    assert r.max_kw[r.stations.index("CA-101")] == 11.0 and r.max_kw[0] == cfg.fleet.charge_power_kw
    day0 = sum(g.requested if g.requested is not None else 7.0 for g in sessions if g.arrival.day == 4)
    assert r.params.day_kwh(0) == pytest.approx(day0)
    # With `sessions_reference = "declared"` each day's reference carries that day's requests (no operator's curve).
    declared = _config(csv_path, sessions_default_kwh=7.0, station_power_kw={"CA-101": 11.0},
                       sessions_reference="declared")
    _, _, ref = simulated_reference(declared, "load", 0, 2)
    assert ref[:144].sum() / 6 == pytest.approx(day0)
    assert ref[144:].sum() / 6 == pytest.approx(r.params.day_kwh(1))
    assert simulated_daily_kwh(declared) == pytest.approx(r.params.daily_kwh.mean())


def test_fleet_takes_at_most_the_request_and_splits_shortfall(tmp_path):
    day = datetime(2020, 5, 4, tzinfo=LA)
    at = lambda h: day + timedelta(hours=h)  # noqa: E731
    sessions = [
        Gen("reach", "A", at(8), at(12), 8.0, at(12), 8.0),  # 4 h at 5 kW: 20 kWh possible, asks 8
        Gen("unreach", "B", at(9), at(11), 30.0, at(11), 9.0),  # 2 h: at most 10 of 30 kWh
        Gen("early", "C", at(9), at(10), 15.0, at(15), 5.0),  # declared 15:00, leaves at 10:00
        Gen("over", "D", at(9), at(17), 6.0, at(13), 6.0),  # stays 4 h past the declared 13:00
    ]
    cfg = _config(write_csv(tmp_path / "h.csv", sessions, gz=False))
    fleet = SessionFleet(cfg)
    res = simulate(cfg, make_policy("uncontrolled"), 1, "load", fleet=fleet)
    r = fleet.replay
    got = dict(zip(r.session_id, fleet.delivered_kwh, strict=True))
    assert got["reach"] == pytest.approx(8.0) and got["over"] == pytest.approx(6.0)  # never more than asked
    assert got["unreach"] == pytest.approx(10.0) and got["early"] == pytest.approx(5.0)
    d = res.days[0]
    assert (d.departures, d.deadline_misses) == (4, 1) and d.shortfall_kwh == pytest.approx(20.0)
    o = outcomes(r, fleet.delivered_kwh, 10)
    b = drivers_summary(r, o, 10)
    assert (b["sessions"], b["served"], b["left_early"], b["unreachable"], b["controller"], b["overstays"]) == (
        4, 2, 1, 1, 0, 1)
    assert b["left_early_kwh"] == pytest.approx(10.0) and b["unreachable_kwh"] == pytest.approx(20.0)
    assert b["overstay_h_mean"] == pytest.approx(4.0) and b["delivered_share"] == pytest.approx(29 / 59)
    assert b["shortfall_kwh"] == pytest.approx(b["left_early_kwh"] + b["controller_kwh"] + b["unreachable_kwh"])
    # A station's own power (fleet.station_power_kw): 10 kW at B reaches 20 of the 30 kWh asked.
    fast = _config(cfg.fleet.sessions_file, station_power_kw={"B": 10.0})
    fleet10 = SessionFleet(fast)
    simulate(fast, make_policy("uncontrolled"), 1, "load", fleet=fleet10)
    assert dict(zip(r.session_id, fleet10.delivered_kwh, strict=True))["unreach"] == pytest.approx(20.0)
    # `latest` charges only the critical: the 8 kWh stay is still met, the controller's share stays 0.
    fleet2 = SessionFleet(cfg)
    simulate(cfg, make_policy("latest"), 1, "load", fleet=fleet2)
    assert drivers_summary(r, outcomes(r, fleet2.delivered_kwh, 10), 10)["controller_kwh"] == pytest.approx(0.0)
    # Delivering nothing would be the controller's shortfall for the reachable stays.
    none = drivers_summary(r, outcomes(r, np.zeros(r.n_sessions), 10), 10)
    assert none["controller_kwh"] == pytest.approx(8 + 10 + 6) and none["controller"] == 3


def test_bundled_caltech_replay_is_deterministic():
    cfg = resolve_sessions(parse_config({"fleet": {"source": "sessions", "sessions_file": str(CALTECH_SESSIONS),
                                                   "sessions_start": "2020-02-03"}}))
    f = load_sessions(CALTECH_SESSIONS)
    assert len(f.records) == 1269 and not f.problems and cfg.fleet.n_evs == 49
    a = simulate(cfg, make_policy("greedy"), 2, "pv")
    b = simulate(cfg, make_policy("greedy"), 2, "pv")
    assert [d.as_dict() for d in a.days] == [d.as_dict() for d in b.days]
    assert a.days[0].departures > 30 and a.days[0].energy_kwh > 100


def test_wrong_fleet_size_unknown_stations_and_empty_windows(tmp_path):
    _, csv_path, _ = _files(tmp_path)
    cfg = _config(csv_path).with_fleet_size(3)
    with pytest.raises(ConfigError, match="one EV slot per station"):
        SessionFleet(cfg)
    with pytest.raises(ConfigError, match="station_power_kw: station 'CA-999' is not in"):
        SessionFleet(_config(csv_path, station_power_kw={"CA-999": 7.0}))
    late = _config(csv_path, sessions_start="2020-06-01")  # after the file: an empty replay, nothing happens
    res = simulate(late, make_policy("greedy"), 1, "pv")
    assert res.days[0].energy_kwh == 0 and res.days[0].departures == 0
