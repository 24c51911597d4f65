"""OpenADR events → the site's curve, without HTTP or the bus: units, the grid, reductions, prices, priorities, the
opt rule, and the VEN's state (`VenCore`) through new, repeated, modified, cancelled, absent, past and broken
events (docs/openadr.md)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from common.control.reference import ReferenceCurve
from common.model.config import Case, Config
from common.model.rewards import reference_kw
from services.openadr_ven.core import VenCore
from services.openadr_ven.signals import (
    INVALID_DATA,
    SIGNAL_NOT_SUPPORTED,
    EventBook,
    EventError,
    OptRule,
    opt_decision,
    parse_event,
)

CAL = Config().time.calendar()
STEP = 600.0
T0 = CAL.epoch_s + 100 * STEP  # on the grid


def _at(t: float) -> datetime:
    return datetime.fromtimestamp(t, UTC)


def event(values, start=T0, step=STEP, name="LOAD_DISPATCH", typ="setpoint", unit="W", scale="k", event_id="e1",
          mod=0, priority=0, status="far", extra_signals=(), **desc) -> dict:
    """An event as openleadr parses one (`openleadr.messaging.parse_message`)."""
    ivs = [{"dtstart": _at(start + i * step), "duration": timedelta(seconds=step), "signal_payload": v, "uid": i}
           for i, v in enumerate(values)]
    sig = {"signal_name": name, "signal_type": typ, "signal_id": "s", "intervals": ivs}
    if unit is not None:
        sig["measurement"] = {"name": "powerReal", "description": "RealPower", "unit": unit, "scale": scale}
    return {"event_descriptor": {"event_id": event_id, "modification_number": mod, "priority": priority,
                                 "event_status": status, "market_context": "oadr://t", **desc},
            "active_period": {"dtstart": _at(start), "duration": timedelta(seconds=step * len(values))},
            "event_signals": [sig, *extra_signals], "response_required": "always"}


def _book(**kw) -> EventBook:
    return EventBook(CAL.epoch_s, STEP, **kw)


def _k(t: float) -> int:
    return round((t - CAL.epoch_s) / STEP)


@pytest.mark.parametrize(("unit", "scale", "sent", "kw"), [
    ("W", "k", 12.345, 12.345), ("W", "none", 12345.0, 12.345), ("W", "M", 0.5, 500.0), ("kW", "none", 7.1, 7.1),
    ("MW", "none", 0.002, 2.0),
])
def test_a_setpoint_in_its_unit_and_scale_becomes_kw(unit, scale, sent, kw):
    e = parse_event(event([sent], unit=unit, scale=scale))
    assert e.kind == "setpoint" and e.power.values[0] == pytest.approx(kw, rel=1e-12)
    if (unit, scale) == ("W", "k"):
        assert e.power.values[0] == sent  # kW as sent: bit for bit


def test_a_kw_curve_on_the_grid_arrives_bit_for_bit_and_a_step_covered_in_part_mixes_with_the_base():
    values = [0.1, 1 / 3, 40.6, 1e-9]
    book = _book()
    book.put(parse_event(event(values)))
    kw, _ = book.curve(_k(T0), _k(T0) + 4)
    assert kw.tolist() == values
    base = ReferenceCurve(CAL.epoch_s, STEP)
    base.put(T0 - STEP, STEP, [2.0] * 4)
    book = _book(base=base)
    book.put(parse_event(event([8.0], start=T0 + 150, step=300)))  # a quarter into step 0 for half of it
    kw, _ = book.curve(_k(T0), _k(T0) + 2)
    assert kw.tolist() == [0.5 * 8.0 + 0.5 * 2.0, 2.0]


def test_a_reduction_over_a_window_on_a_flat_base_is_the_ramp_cases_reference():
    """The ramp service: a flat purchase, and an event taking (1 − drop) of it away over 17:00–21:00."""
    config = Config(case=Case.ramp)
    e = 600.0
    want = reference_kw(config, Case.ramp, e)  # per simulation step of a day
    level = float(want[0])
    day0 = CAL.epoch_s + CAL.day_start_min(0) * 60.0
    base = ReferenceCurve(CAL.epoch_s, STEP)
    base.put(day0, STEP, [level] * want.size)
    book = _book(base=base)
    r = config.ramp
    start = day0 + r.drop_start_h * 3600
    book.put(parse_event(event([-(1 - r.drop_fraction) * level], start=start, step=(r.drop_end_h - r.drop_start_h)
                               * 3600, typ="delta")))
    kw, _ = book.curve(_k(day0), _k(day0) + want.size)
    np.testing.assert_allclose(kw, want, rtol=1e-12)
    mult = _book(base=base)
    mult.put(parse_event(event([r.drop_fraction], start=start, step=4 * 3600, typ="multiplier", unit=None)))
    np.testing.assert_allclose(mult.curve(_k(day0), _k(day0) + want.size)[0], want, rtol=1e-12)


def test_simple_levels_map_to_multipliers_of_the_base_and_an_unmapped_one_opts_out():
    base = ReferenceCurve(CAL.epoch_s, STEP)
    base.put(T0, STEP, [10.0] * 4)
    book = _book(base=base, simple_levels={0: 1.0, 1: 0.5, 2: 0.25})
    e = parse_event(event([0, 1, 2, 1], name="SIMPLE", typ="level", unit=None))
    rule = OptRule(capacity_kw=100.0, expected_daily_kwh=100.0)
    assert opt_decision(e, rule, book)[0]
    book.put(e)
    assert book.curve(_k(T0), _k(T0) + 4)[0].tolist() == [10.0, 5.0, 2.5, 5.0]
    ok, why = opt_decision(parse_event(event([3], name="SIMPLE", typ="level", unit=None)), rule, book)
    assert not ok and "SIMPLE level 3 has no mapping" in why


def test_a_price_signal_rides_on_the_schedule_and_a_price_only_event_is_opted_in():
    price = {"signal_name": "ELECTRICITY_PRICE", "signal_type": "price", "signal_id": "p",
             "intervals": [{"dtstart": _at(T0), "duration": timedelta(seconds=1200), "signal_payload": 0.31}]}
    e = parse_event(event([5.0, 6.0], extra_signals=[price]))
    book = _book()
    book.put(e)
    kw, p = book.curve(_k(T0), _k(T0) + 3)
    assert kw[:2].tolist() == [5.0, 6.0] and p[:2].tolist() == [0.31, 0.31] and np.isnan(p[2])
    only = dict(event([1.0]), event_signals=[price])
    assert opt_decision(parse_event(only), OptRule(1.0, 1.0), book) == (True, "a price only: carried on the schedule")


def test_overlapping_events_the_higher_priority_wins_then_the_latest():
    book = _book()
    book.put(parse_event(event([1.0, 1.0, 1.0], event_id="low", priority=0)))
    book.put(parse_event(event([2.0], start=T0 + STEP, event_id="p2", priority=2)))
    book.put(parse_event(event([3.0, 3.0], start=T0 + STEP, event_id="p1", priority=1)))
    book.put(parse_event(event([4.0], start=T0 + 2 * STEP, event_id="later", priority=1)))
    assert book.curve(_k(T0), _k(T0) + 3)[0].tolist() == [1.0, 3.0, 4.0]
    assert book.overlaps(book.events["low"]) == ["later", "p1", "p2"]


@pytest.mark.parametrize(("change", "reason", "code"), [
    (lambda e: e["event_signals"][0]["intervals"][0].update(signal_payload=-3.0), "malformed_event", INVALID_DATA),
    (lambda e: e["event_signals"][0]["intervals"][0].update(signal_payload=float("nan")), "malformed_event",
     INVALID_DATA),
    (lambda e: e["event_signals"][0]["intervals"][0].update(signal_payload="ten"), "malformed_event", INVALID_DATA),
    (lambda e: e["event_signals"][0]["intervals"][0].pop("duration"), "malformed_event", INVALID_DATA),
    (lambda e: e["event_signals"][0]["measurement"].update(unit="Wh"), "unit", INVALID_DATA),
    (lambda e: e["event_signals"][0]["measurement"].update(scale="x"), "unit", INVALID_DATA),
    (lambda e: e["event_signals"][0].update(signal_name="BID_LOAD"), "unsupported_signal", SIGNAL_NOT_SUPPORTED),
    (lambda e: e["event_signals"].append(dict(e["event_signals"][0])), "malformed_event", INVALID_DATA),
    (lambda e: e["active_period"].update(dtstart="tomorrow"), "malformed_event", INVALID_DATA),
    (lambda e: e["active_period"].update(dtstart=datetime(2020, 1, 1)), "malformed_event", INVALID_DATA),
])
def test_a_broken_event_is_refused_with_its_reason_and_response_code(change, reason, code):
    e = event([5.0, 6.0])
    change(e)
    with pytest.raises(EventError) as info:
        parse_event(e)
    assert (info.value.reason, info.value.code) == (reason, code)


def test_the_opt_rule_refuses_more_power_or_energy_than_the_site_can_take():
    book = _book()
    rule = OptRule(capacity_kw=50.0, expected_daily_kwh=100.0, energy_margin=0.1)
    assert opt_decision(parse_event(event([40.0] * 6)), rule, book)[0]  # 40 kWh in an hour
    ok, why = opt_decision(parse_event(event([60.0])), rule, book)
    assert not ok and "60.0 kW" in why and "50.0 kW" in why
    ok, why = opt_decision(parse_event(event([50.0] * 14)), rule, book)  # 116.7 kWh > 110
    assert not ok and "116.7 kWh" in why
    assert opt_decision(parse_event(event([-1.0], typ="delta")), rule, book) == (
        False, "a reduction, and no base curve over its window to reduce from (base_curve)")
    assert opt_decision(parse_event(event([60.0])), OptRule(50.0, 100.0, mode="always"), book)[0]


class _Sink:
    def __init__(self) -> None:
        self.got: list[tuple[float, float, list[float], object, object]] = []

    def __call__(self, *a) -> None:
        self.got.append(a)


def _core(base: ReferenceCurve | None = None) -> tuple[VenCore, _Sink, list[str]]:
    sink, lines = _Sink(), []
    core = VenCore(_book(base=base), OptRule(100.0, 1000.0), sink, lines.append)
    return core, sink, lines


def test_the_ven_publishes_an_event_once_republishes_a_modification_and_withdraws_a_cancel_from_now():
    base = ReferenceCurve(CAL.epoch_s, STEP)
    base.put(T0, STEP, [3.0] * 6)
    core, sink, lines = _core(base)
    r = core.on_distribute([event([10.0, 20.0, 30.0])], T0 + 1)
    assert r == [{"event_id": "e1", "modification_number": 0, "response_code": 200, "response_description": "OK",
                  "opt_type": "optIn"}]
    assert sink.got == [(T0, STEP, [10.0, 20.0, 30.0], None, None)]
    assert core.on_distribute([event([10.0, 20.0, 30.0])], T0 + 2) == r and len(sink.got) == 1  # the same again
    core.on_distribute([event([11.0, 21.0, 31.0], mod=1)], T0 + STEP + 5)
    assert sink.got[-1] == (T0 + STEP, STEP, [21.0, 31.0], None, None)  # from the current step on
    r = core.on_distribute([event([11.0, 21.0, 31.0], mod=2, status="cancelled")], T0 + 2 * STEP)
    assert r[0]["opt_type"] == "optIn" and sink.got[-1] == (T0 + 2 * STEP, STEP, [3.0], None, None)
    assert core.counts == {"opt_in": 2, "modified": 1, "cancelled": 1}  # in to each version
    assert any("cancelled by the VTN" in line for line in lines)


def test_an_event_the_vtn_no_longer_lists_is_withdrawn_and_a_past_one_is_ignored_unanswered():
    core, sink, _ = _core()
    core.on_distribute([event([10.0, 20.0])], T0)
    assert core.on_distribute([event([1.0], start=T0 - 3 * STEP, event_id="old")], T0) == []
    assert sink.got[-1] == (T0, STEP, [0.0, 0.0], None, None)  # e1 absent: back to 0 kW (no base)
    assert core.counts["absent"] == 1 and core.counts["past"] == 1


def test_an_out_of_sequence_or_broken_modification_is_answered_and_counted():
    core, sink, _ = _core()
    core.on_distribute([event([10.0], mod=3)], T0)
    r = core.on_distribute([event([99.0], mod=2)], T0)
    assert r[0]["response_code"] == 450 and sink.got[-1][2] == [10.0]
    broken = event([10.0], mod=4)
    broken["event_signals"][0]["intervals"][0]["signal_payload"] = -1.0
    r = core.on_distribute([broken], T0)
    assert (r[0]["response_code"], r[0]["opt_type"]) == (454, "optOut")
    assert sink.got[-1][2] == [0.0]  # the old form is gone with it
    assert core.counts["out_of_sequence"] == 1 and core.counts["malformed_event"] == 1


def test_a_clock_offset_moves_the_events_onto_our_clock_and_a_flag_rides_on_the_curve_in_force():
    core, sink, _ = _core()
    core.on_distribute([event([10.0, 20.0])], T0)
    core.set_shift(-600.0, T0)  # the VTN's clock is 10 min behind ours: its T0 is our T0 + 600
    assert sink.got[-1][0] == T0 and sink.got[-1][2] == [0.0, 10.0, 20.0]
    core.set_flag("vtn", "unreachable", T0 + STEP)
    assert sink.got[-1] == (T0 + STEP, STEP, [10.0, 20.0], None, "vtn: unreachable")
    core.set_flag("vtn", None, T0 + STEP)
    assert sink.got[-1][4] is None


def test_a_new_clock_offset_is_published_with_its_own_flag_never_with_the_previous_ones():
    # The VTN's clock read 2 s differently (the Date header's jitter at the threshold): the curve moves and its
    # flag's text with it, in every schedule sent (a schedule with -1200's curve and -600's text misleads).
    base = ReferenceCurve(CAL.epoch_s, STEP)
    base.put(T0, STEP, [3.0] * 6)
    core, sink, _ = _core(base)
    core.on_distribute([event([10.0, 20.0])], T0)
    core.set_shift(-600.0, T0, "at -600")
    n = len(sink.got)
    core.set_shift(-1200.0, T0, "at -1200")
    assert sink.got[n:] and {g[4] for g in sink.got[n:]} == {"clock: at -1200"}
    assert sink.got[-1] == (T0, STEP, [3.0, 3.0, 10.0, 20.0], None, "clock: at -1200")  # the base steps too
    core.set_shift(0.0, T0, None)
    assert sink.got[-1][4] is None and sink.got[-1][2][:2] == [10.0, 20.0]
