"""The web monitor's figures (`MonitorState`), fed hand-made messages: the chart, today's numbers, the day
summaries, the EV table, latency, fail-safe steps, the quiet state and the delta stream."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from common.model.config import Config
from common.wire.columns import ChargeCommandColumns, EVStatusColumns, f64_bytes, u8_bytes
from common.wire.messages import ChargeCommand, EVStatus, EVStatusBatch, Tick
from services.monitor import BusEvent
from services.webmon.state import MonitorState
from tests.webmon.conftest import EPOCH, event, telemetry


def state(**kw) -> MonitorState:
    return MonitorState(Config(), "t", now=0.0, **kw)


def feed_day(st: MonitorState, fleet: list[float], pv: list[float], first: int = 0, at0: float = 1000.0) -> None:
    for i, (f, p) in enumerate(zip(fleet, pv, strict=True)):
        st.apply(event("telemetry", telemetry(first + i, f, p), at=at0 + i))


def test_a_whole_pv_day_gives_the_chart_today_and_the_day_summary_of_the_run() -> None:
    rng = np.random.default_rng(3)
    fleet, pv = rng.uniform(0, 30, 144).round(3).tolist(), rng.uniform(0, 25, 144).round(3).tolist()
    st = state()
    feed_day(st, fleet[:100], pv[:100])
    snap = json.loads(json.dumps(st.snapshot(now=1100.0)))  # what a page receives
    assert snap["signal"] == "pv" and snap["chart"]["day"] == 0
    assert [p["fleet_kw"] for p in snap["chart"]["points"]] == fleet[:100]
    assert [p["minute"] for p in snap["chart"]["points"]] == [10 * i for i in range(100)]
    used = np.minimum(fleet[:100], pv[:100]).sum()
    assert snap["today"]["reward"] == pytest.approx(used)
    assert snap["today"]["pv_utilisation"] == pytest.approx(used / sum(pv[:100]))
    assert snap["today"]["partial"] and snap["today"]["steps_seen"] == 100 and snap["days"] == []
    feed_day(st, fleet[100:], pv[100:], first=100)
    (day,) = st.snapshot()["days"]  # the day's last step closes it
    assert day["day"] == 0 and not day["partial"] and day["steps_seen"] == 144
    assert day["energy_kwh"] == pytest.approx(sum(fleet) / 6)
    assert day["pv_kwh"] == pytest.approx(sum(pv) / 6)
    assert day["pv_utilisation"] == pytest.approx(np.minimum(fleet, pv).sum() / sum(pv))
    st.apply(event("telemetry", telemetry(144, 5.0, 6.0)))  # day 1 starts: a new chart
    snap = st.snapshot()
    assert snap["chart"]["day"] == 1 and len(snap["chart"]["points"]) == 1 and len(snap["days"]) == 1


def test_tracking_rmse_and_a_day_seen_from_the_middle_is_partial() -> None:
    st = state()
    ref, fleet = [40.0, 42.0, 44.0, 46.0], [38.0, 45.0, 44.0, 50.0]
    for i, (r, f) in enumerate(zip(ref, fleet, strict=True)):
        st.apply(event("telemetry", telemetry(140 + i, f, pv=None, reference=r)))
    (day,) = st.snapshot()["days"]
    assert st.signal == "reference" and day["partial"] and day["steps_seen"] == 4
    assert day["tracking_rmse_kw"] == pytest.approx(math.sqrt(np.mean((np.array(ref) - fleet) ** 2)))
    assert day["reward"] == pytest.approx(-sum((r - f) ** 2 for r, f in zip(ref, fleet, strict=True)))


def test_departures_per_day_come_from_the_aggregators_cumulative_counts_even_across_its_restart() -> None:
    st = state()
    counts = [0, 2, 2, 5] + [5] * 139 + [7]  # day 0: 7 departures
    for k, c in enumerate(counts):
        st.apply(event("telemetry", telemetry(k, 1.0, 1.0, departures=c, deadline_misses=c // 5)))
    st.apply(event("telemetry", telemetry(144, 1.0, 1.0, departures=8, deadline_misses=1)))
    st.apply(event("telemetry", telemetry(145, 1.0, 1.0, departures=2, deadline_misses=0)))  # restarted: from 0
    for k in range(146, 288):
        st.apply(event("telemetry", telemetry(k, 1.0, 1.0, departures=3, deadline_misses=0)))
    d0, d1 = st.snapshot()["days"]
    assert (d0["departures"], d0["deadline_misses"]) == (7, 1)
    assert (d1["departures"], d1["deadline_misses"]) == (1 + 2 + 1, 0)


def test_the_latest_telemetry_is_passed_on_whole_with_flags_and_fallbacks_whatever_their_keys() -> None:
    st = state()
    flags = {"pv": "feed silent for 30 min: holding 3.0 kW", "something_new": "a flag this page never heard of"}
    st.apply(event("telemetry", telemetry(5, 3.0, 4.0, flags=flags, overstays=2,
                                          fallbacks={"departure": 3, "energy_to_full": 1})))
    latest = st.snapshot()["latest"]
    assert latest["flags"] == flags and latest["overstays"] == 2
    assert latest["fallbacks"] == {"departure": 3, "energy_to_full": 1} and latest["fleet_kw"] == 3.0


def _status(ev: str, t: float, **kw) -> EVStatus:
    fields = dict(seq=1, time=t, ev_id=ev, station_id=f"st-{ev}", plugged=True, departure=t + 3 * 3600,
                  energy_needed_kwh=10.0, energy_to_full_kwh=12.0, power_kw=0.0, max_power_kw=5.0, soc=0.3)
    fields.update(kw)
    return EVStatus(**fields)


def test_the_ev_table_from_statuses_and_commands_with_laxity_overstay_assumed_and_fail_safe() -> None:
    st = state()
    t = EPOCH + 3600.0
    st.apply(event("status", _status("a", t)))  # 3 h to go, 2 h of charging at 5 kW: laxity 60 min
    st.apply(event("status", _status("b", t, departure=t - 600.0, energy_needed_kwh=1.0)))  # overstaying
    st.apply(event("status", _status("e", t, energy_needed_kwh=0.0, soc=1.0)))  # full: never urgent
    st.apply(event("status", _status("c", t, departure=None, energy_to_full_kwh=None, soc=None)))  # unknowns
    st.apply(event("status", _status("d", t, plugged=False, departure=None)))
    st.apply(event("cmd", ChargeCommand(seq=1, time=t, ev_id="a", power_kw=5.0, forced=True, valid_until=t + 1500)))
    st.apply(event("cmd", ChargeCommand(seq=1, time=t - 3600, ev_id="c", power_kw=0.0, forced=False,
                                        valid_until=t - 2100)))
    rows = {r["ev_id"]: r for r in st.snapshot()["evs"]}
    a, b, c, d = rows["a"], rows["b"], rows["c"], rows["d"]
    assert a["laxity_min"] == pytest.approx(180 - 120) and a["cmd_kw"] == 5.0 and a["forced"] and not a["failsafe"]
    assert a["soc"] == 0.3 and a["assumed"] == [] and not a["overstay"]
    assert b["overstay"] and b["laxity_min"] == pytest.approx(-10 - 20)  # 1 kWh at 5 kW: two 10-min steps
    assert rows["e"]["laxity_min"] is None and not rows["e"]["overstay"]
    assert c["assumed"] == ["departure", "energy_to_full"] and c["laxity_min"] is None and c["soc"] is None
    assert c["failsafe"]  # its command expired before its latest status
    assert d["plugged"] is False and d["departure"] is None and d["laxity_min"] is None
    assert st.counters()["evs_on_failsafe"] == 1 and st.counters()["evs_plugged"] == 4


def test_gateway_batches_and_columns_fill_the_same_rows() -> None:
    st = state()
    t = EPOCH
    st.apply(event("status_batch", EVStatusBatch(seq=1, time=t, gateway_id="gw", statuses=[_status("x", t)])))
    cols = EVStatusColumns(
        seq=1, time=t, gateway_id="gw2", ev_id=["y", "z"], station_id=["s1", "s2"], plugged=u8_bytes(np.array([1, 0])),
        departure=f64_bytes(np.array([np.nan, np.nan])), energy_needed_kwh=f64_bytes(np.array([2.0, 0.0])),
        energy_to_full_kwh=f64_bytes(np.array([np.nan, 5.0])), power_kw=f64_bytes(np.array([7.0, 0.0])),
        max_power_kw=f64_bytes(np.array([11.0, 11.0])), soc=f64_bytes(np.array([np.nan, 0.9])))
    st.apply(event("status_batch", cols))
    st.apply(event("cmd_batch", ChargeCommandColumns(
        seq=1, time=t, gateway_id="gw2", ev_id=["y"], power_kw=f64_bytes(np.array([6.5])),
        forced=u8_bytes(np.array([0])), valid_until=f64_bytes(np.array([t + 1500.0])))))
    rows = {r["ev_id"]: r for r in st.snapshot()["evs"]}
    assert rows["x"]["gateway_id"] == "gw" and rows["x"]["energy_needed_kwh"] == 10.0
    y, z = rows["y"], rows["z"]
    assert y["station_id"] == "s1" and y["gateway_id"] == "gw2" and y["power_kw"] == 7.0 and y["cmd_kw"] == 6.5
    assert y["assumed"] == ["departure", "energy_to_full"] and y["soc"] is None and y["departure"] is None
    assert z["plugged"] is False and z["soc"] == 0.9
    json.dumps(st.snapshot(), allow_nan=False)  # NaN never reaches a page


def test_stations_that_do_not_do_as_told_show_by_station_in_the_table_and_the_counters() -> None:
    from services.monitor import format_line

    st = state()
    t = EPOCH
    cols = EVStatusColumns(
        seq=1, time=t, gateway_id="gw", ev_id=["p", "q", "r"], station_id=["CP-1", "CP-2", "CP-3"],
        plugged=u8_bytes(np.array([1, 1, 1])), departure=f64_bytes(np.full(3, np.nan)),
        energy_needed_kwh=f64_bytes(np.full(3, 5.0)), energy_to_full_kwh=f64_bytes(np.full(3, np.nan)),
        power_kw=f64_bytes(np.array([11.0, 0.0, 4.0])), max_power_kw=f64_bytes(np.full(3, 11.0)),
        soc=f64_bytes(np.full(3, np.nan)), not_following=u8_bytes(np.array([1, 0, 0])),
        not_drawing=u8_bytes(np.array([0, 1, 0])))
    st.apply(event("status_batch", cols))
    tel = telemetry(0, 15.0, reference=16.0, pv=None, not_following=["CP-1"], not_drawing=["CP-2"], fixed_kw=11.0)
    st.apply(event("telemetry", tel))
    rows = {r["ev_id"]: r for r in st.snapshot()["evs"]}
    assert [rows[e]["deviation"] for e in "pqr"] == ["not_following", "not_drawing", None]
    assert st.counters()["closed_loop"] == {"not_following": ["CP-1"], "not_drawing": ["CP-2"], "fixed_kw": 11.0}
    line = format_line(tel, Config().time.calendar().zone)  # the terminal monitor
    assert line.endswith("not following: CP-1 (11.0 kW fixed)  not drawing: CP-2")
    assert "not following" not in format_line(telemetry(1, 15.0), Config().time.calendar().zone)


def test_lockstep_latency_is_tick_to_ack_at_control_steps_and_an_unacked_tick_is_a_fail_safe_step() -> None:
    st = state()
    for k in range(6):
        st.apply(event("tick", Tick(seq=k + 1, time=EPOCH + 600 * k, step=k), at=100.0 + k))
        if k == 2:
            continue  # no ack: the stations ran this step on their fail-safe
        st.apply(event("ack", Tick(seq=k + 1, time=EPOCH + 600 * k, step=k), at=100.0 + k + 0.01 * (k + 1)))
    st.apply(event("ack", Tick(seq=9, time=EPOCH + 600 * 7, step=7), at=108.0))  # before its tick
    st.apply(event("tick", Tick(seq=9, time=EPOCH + 600 * 7, step=7), at=108.1))
    st.apply(event("tick", Tick(seq=10, time=EPOCH + 600 * 8, step=8), at=109.0))
    c = st.counters()
    assert c["failsafe_steps"] == 1  # step 2 only: 7 was acked early, 8 is still open
    assert c["latency"]["source"] == "tick → ack"
    # control steps (every second step) 0 and 4 were timed: 10 ms and 50 ms
    assert c["latency"]["n"] == 2 and c["latency"]["last_ms"] == pytest.approx(50.0)
    assert c["latency"]["p50_ms"] == pytest.approx(30.0)


def test_live_latency_is_telemetry_time_to_arrival() -> None:
    st = state()
    t = telemetry(3, 1.0, 1.0)
    st.apply(event("telemetry", t, at=t.time + 0.25))
    assert st.counters()["latency"]["last_ms"] == pytest.approx(250.0)
    assert st.counters()["latency"]["source"] == "telemetry time → arrival"


def test_quiet_after_the_threshold_and_the_adaptive_threshold() -> None:
    st = state(quiet_after_s=3.0)
    assert st.status(now=2.0)["waiting"] and not st.status(now=2.0)["quiet"]
    assert st.status(now=3.5)["quiet"]  # nothing at all since the start
    st.apply(event("telemetry", telemetry(0, 1.0, 1.0), at=10.0))
    assert not st.status(now=12.9)["quiet"] and st.status(now=13.1)["quiet"]
    auto = state()
    assert auto.quiet_threshold_s() == 3 * 1200  # nothing seen yet: three control steps
    for k in range(10):
        auto.apply(event("telemetry", telemetry(k, 1.0, 1.0), at=100.0 + 4.0 * k))
    assert auto.quiet_threshold_s() == pytest.approx(12.0)  # 3 × the usual gap of 4 s
    fast = state()
    for k in range(10):
        fast.apply(event("telemetry", telemetry(k, 1.0, 1.0), at=100.0 + 0.01 * k))
    assert fast.quiet_threshold_s() == 5.0  # never shorter than 5 s


def test_deltas_carry_only_what_changed_and_the_whole_chart_when_the_day_changes() -> None:
    st = state()
    feed_day(st, [1.0, 2.0], [1.0, 1.0])
    d1 = st.take_delta()
    assert d1["chart"]["from"] == 0 and len(d1["chart"]["points"]) == 2
    st.snapshot()  # a page connecting does not move the shared stream
    st.apply(event("telemetry", telemetry(2, 3.0, 1.0)))
    st.apply(event("status", _status("a", EPOCH)))
    d2 = st.take_delta()
    assert d2["chart"]["from"] == 2 and [p["fleet_kw"] for p in d2["chart"]["points"]] == [3.0]
    assert [r["ev_id"] for r in d2["evs"]] == ["a"] and "days" not in d2
    d3 = st.take_delta()
    assert d3["chart"]["points"] == [] and d3["evs"] == [] and not st.dirty
    st.apply(event("telemetry", telemetry(150, 1.0, 1.0)))  # a later day: its chart from the start
    d4 = st.take_delta()
    assert d4["chart"] == {"day": 1, "from": 0, "points": d4["chart"]["points"]} and len(d4["chart"]["points"]) == 1
    assert [d["day"] for d in d4["days"]] == [0] and d4["days"][0]["partial"]
    st.apply(event("telemetry", telemetry(150, 9.0, 1.0)))  # the same step again: replaced, chart resent
    d5 = st.take_delta()
    assert d5["chart"]["from"] == 0 and [p["fleet_kw"] for p in d5["chart"]["points"]] == [9.0]


def test_presence_of_services_and_stations() -> None:
    st = state()
    for name, up, station, at in (("aggregator", True, False, 5.0), ("wb-1", True, True, 6.0),
                                  ("wb-2", True, True, 7.0), ("wb-2", False, True, 8.0)):
        st.apply(BusEvent("presence", "evfleet/t/alive/x", None, at, (name, up, station)))
    c = st.counters()
    assert c["services"] == {"aggregator": {"up": True, "since": 5.0}}
    assert c["stations"]["present"] == ["wb-1"] and c["stations"]["absent"] == {"wb-2": 8.0}


def test_a_learning_site_s_model_refit_and_gate_reach_the_page_and_the_terminal() -> None:
    from services.monitor import format_line

    st = state()
    learning = {"model": "m3 (gate, night 2)", "explore": "0.1 within ±2 EV(s) of the incumbent",
                "refit": "night 3 running", "gate": "night 3: m4 refused: -12,521 kW² a day against m3"}
    tel = telemetry(0, 15.0, reference=16.0, pv=None, policy="fqi m3", learning=learning)
    st.apply(event("telemetry", tel))
    assert st.snapshot()["latest"]["learning"] == learning  # the page's Learning card (monitor.js) shows these
    line = format_line(tel, Config().time.calendar().zone)
    assert "fqi m3" in line
    assert line.endswith("refit night 3 running  night 3: m4 refused: -12,521 kW² a day against m3")
    assert "refit" not in format_line(telemetry(1, 15.0, learning={"refit": "idle", "model": "greedy"}),
                                      Config().time.calendar().zone)
