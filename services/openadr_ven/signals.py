"""OpenADR 2.0b events as the site's purchased curve: pure conversions, no I/O (docs/openadr.md).

`parse_event` turns one event as openleadr parses it (a dict) into an `Event`: its signals' intervals
in epoch seconds on the site's clock and in kW (the signal's unit and `siScaleCode` applied), its
price, its priority, or raises `EventError` with the reason counted and the OpenADR response code
sent. `EventBook` holds the events opted in over a base curve (the curve without them) and gives
the effective curve on the site's simulation-step grid; `opt_decision` is the documented opt rule.

Signal mapping (docs/openadr.md, "Signal mapping"):

- `LOAD_DISPATCH` `setpoint` (and `LOAD_CONTROL` `x-loadControlSetpoint`): the kW bought over each
  interval — the load case's purchased curve;
- `LOAD_DISPATCH` `delta` (and `LOAD_CONTROL` `x-loadControlLevelOffset`): kW added to the base
  (negative: a reduction) — the ramp service; `multiplier` (and `x-loadControlCapacity`): the base
  times the value; `x-loadControlPercentOffset`: the base times 1 + value/100;
- `SIMPLE` `level` 0–3: the base times the configured multiplier of the level (`simple_levels`);
  a level without one is an opt-out, said in the log;
- `ELECTRICITY_PRICE` / `ENERGY_PRICE` `price`: currency per kWh, carried on the schedule.

A step an event covers in part buys the event's value over the part it covers and the curve beneath
over the rest. Overlapping events: the higher priority wins (OpenADR: 1 is the highest, 0 none — the
lowest); at equal priority the one received (or modified) last.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime, timedelta

import numpy as np

from common.control.reference import ReferenceCurve
from common.wire.messages import MAX_BATCH, MAX_PRICE, MAX_SITE_KW

# OpenADR status codes (the 2.0b profile's; openleadr.enums.STATUS_CODES).
OK = 200
OUT_OF_SEQUENCE = 450
INVALID_DATA = 454
SIGNAL_NOT_SUPPORTED = 460

MAX_EVENT_S = 31 * 86_400  # an event longer than a month is not a demand-response event
_SCALE = {"p": -12, "n": -9, "micro": -6, "m": -3, "c": -2, "d": -1, "none": 0, "k": 3, "M": 6, "G": 9, "T": 12}
_POWER_UNITS = {"W": 0, "kW": 3, "MW": 6, "GW": 9}  # itemUnits of a power (powerReal's own is W)

# (signal name, signal type) → how its payload acts on the curve
_POWER_KINDS = {
    ("LOAD_DISPATCH", "setpoint"): "setpoint", ("LOAD_CONTROL", "x-loadControlSetpoint"): "setpoint",
    ("LOAD_DISPATCH", "delta"): "delta", ("LOAD_CONTROL", "x-loadControlLevelOffset"): "delta",
    ("LOAD_DISPATCH", "multiplier"): "multiplier", ("LOAD_CONTROL", "x-loadControlCapacity"): "multiplier",
    ("LOAD_CONTROL", "x-loadControlPercentOffset"): "percent",
    ("SIMPLE", "level"): "level", ("simple", "level"): "level",
}
_PRICE_NAMES = ("ELECTRICITY_PRICE", "ENERGY_PRICE")


class EventError(ValueError):
    """An event the VEN cannot apply: `reason` (counted, logged) and the OpenADR `code` it answers with."""

    def __init__(self, reason: str, detail: str, code: int = INVALID_DATA) -> None:
        super().__init__(detail)
        self.reason, self.code = reason, code


@dataclass(frozen=True)
class Intervals:
    """Piecewise-constant values: `values[i]` over `[starts[i], ends[i])`, epoch seconds on the site's clock."""

    starts: np.ndarray
    ends: np.ndarray
    values: np.ndarray

    @property
    def start(self) -> float:
        return float(self.starts[0])

    @property
    def end(self) -> float:
        return float(self.ends[-1])


@dataclass(frozen=True)
class Event:
    """One OpenADR event as the VEN applies it (`parse_event`)."""

    event_id: str
    modification: int
    cancelled: bool
    priority: int  # 1 highest … 0 none (the lowest)
    start_s: float
    end_s: float
    test: bool = False
    response_required: bool = True
    market_context: str = ""
    kind: str | None = None  # setpoint, delta, multiplier, percent, level; None: no power signal (a price only)
    power: Intervals | None = None  # kW (setpoint, delta) or a factor (multiplier, percent, level as sent)
    price: Intervals | None = None  # currency per kWh
    unsupported: tuple[str, ...] = ()  # signals it also carried that the VEN does not act on (logged)

    def energy_kwh(self) -> float:
        """The energy a setpoint event buys (0 for the others)."""
        if self.kind != "setpoint" or self.power is None:
            return 0.0
        return float(np.sum(self.power.values * (self.power.ends - self.power.starts)) / 3600.0)

    def describe(self) -> str:
        what = {"setpoint": "setpoints", "delta": "kW offsets", "multiplier": "multipliers", "percent": "% offsets",
                "level": "SIMPLE levels", None: "no power signal"}[self.kind]
        span = f"{_iso(self.start_s)} … {_iso(self.end_s)}"
        extra = f", {self.price.values.size} prices" if self.price is not None else ""
        return (f"event {self.event_id} (modification {self.modification}, priority {self.priority}): "
                f"{what} {span}{extra}")


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t).astimezone().strftime("%Y-%m-%d %H:%M:%S%z")


def _get(d: object, key: str, where: str) -> object:
    if not isinstance(d, Mapping) or key not in d or d[key] is None:
        raise EventError("malformed_event", f"{where}: no {key}")
    return d[key]


def _epoch(value: object, where: str) -> float:
    if not isinstance(value, datetime):
        raise EventError("malformed_event", f"{where}: {value!r} is not a date-time")
    if value.tzinfo is None:
        raise EventError("malformed_event", f"{where}: {value.isoformat()} has no time zone")
    return value.timestamp()


def _seconds(value: object, where: str) -> float:
    if not isinstance(value, timedelta):
        raise EventError("malformed_event", f"{where}: {value!r} is not a duration")
    return value.total_seconds()


def _scale(value: np.ndarray, exponent: int) -> np.ndarray:
    """`value × 10**exponent`, exact when the exponent is 0 (a kW signal arrives as it was sent)."""
    if exponent == 0:
        return value
    return value * 10.0**exponent if exponent > 0 else value / 10.0**-exponent


def power_exponent(measurement: Mapping | None, where: str, default_unit: str | None = "kW") -> int:
    """The power of ten from the signal's unit (itemUnits × siScaleCode) to kW; EventError if it is no power."""
    if measurement is None:
        if default_unit is None:
            raise EventError("unit", f"{where}: no itemBase: its unit is unknown")
        return _POWER_UNITS[default_unit] - 3
    unit = str(measurement.get("unit") or "")
    scale = str(measurement.get("scale") or "none")
    if unit not in _POWER_UNITS:
        raise EventError("unit", f"{where}: itemUnits {unit!r} is not a power (W, kW, MW)")
    if scale not in _SCALE:
        raise EventError("unit", f"{where}: siScaleCode {scale!r} is not one of {', '.join(_SCALE)}")
    return _POWER_UNITS[unit] + _SCALE[scale] - 3


def _intervals(signal: Mapping, period: tuple[float, float], shift_s: float, where: str) -> Intervals:
    raw = _get(signal, "intervals", where)
    if not isinstance(raw, list) or not raw:
        raise EventError("malformed_event", f"{where}: no intervals")
    if len(raw) > MAX_BATCH:
        raise EventError("malformed_event", f"{where}: {len(raw)} intervals, more than {MAX_BATCH}")
    starts, ends, values = [], [], []
    t = period[0]
    for i, iv in enumerate(raw):
        at = f"{where}: interval {i}"
        # OpenADR's intervals follow one another from the active period's start; openleadr's carry a dtstart.
        start = _epoch(iv["dtstart"], at) - shift_s if isinstance(iv, Mapping) and iv.get("dtstart") else t
        dur = iv.get("duration") if isinstance(iv, Mapping) else None
        length = _seconds(dur, at) if dur is not None else (period[1] - start if i == len(raw) - 1 else -1.0)
        if not length > 0:
            raise EventError("malformed_event", f"{at}: no positive duration")
        v = iv.get("signal_payload") if isinstance(iv, Mapping) else None
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise EventError("malformed_event", f"{at}: payload {v!r} is not a finite number")
        if starts and start < ends[-1] - 1e-6:
            raise EventError("malformed_event", f"{at}: starts before the previous interval ends")
        starts.append(start)
        ends.append(start + length)
        values.append(float(v))
        t = start + length
    return Intervals(np.asarray(starts), np.asarray(ends), np.asarray(values))


def parse_event(raw: Mapping, shift_s: float = 0.0, default_unit: str | None = "kW") -> Event:
    """One event (openleadr's dict) → `Event`, its times moved by `−shift_s` onto the site's clock.

    Raises `EventError` (reason, response code) for what cannot be applied: no id, bad times, a payload
    that is not a finite number, a power in no power unit or out of range, a signal the VEN does not act on
    alone, two power signals in one event."""
    desc = _get(raw, "event_descriptor", "event")
    event_id = str(_get(desc, "event_id", "event_descriptor"))
    where = f"event {event_id}"
    mod = desc.get("modification_number", 0)
    if isinstance(mod, bool) or not isinstance(mod, int) or mod < 0:
        raise EventError("malformed_event", f"{where}: modification number {mod!r}")
    status = str(desc.get("event_status") or "")
    priority = desc.get("priority") or 0
    if isinstance(priority, bool) or not isinstance(priority, int) or priority < 0:
        raise EventError("malformed_event", f"{where}: priority {priority!r}")
    active = _get(raw, "active_period", where)
    start = _epoch(_get(active, "dtstart", f"{where}: active period"), f"{where}: active period") - shift_s
    duration = _seconds(_get(active, "duration", f"{where}: active period"), f"{where}: active period")
    if duration < 0 or duration > MAX_EVENT_S:
        raise EventError("malformed_event", f"{where}: active period of {duration:g} s")
    common = dict(event_id=event_id, modification=mod, cancelled=status == "cancelled", priority=priority,
                  test=bool(desc.get("test_event")), response_required=raw.get("response_required") != "never",
                  market_context=str(desc.get("market_context") or ""))
    if status == "cancelled":  # what it asked no longer matters
        return Event(start_s=start, end_s=start + duration, **common)
    signals = raw.get("event_signals")
    if isinstance(signals, Mapping):  # openleadr nests them one level deeper in some messages
        signals = signals.get("event_signals")
    if not isinstance(signals, list) or not signals:
        raise EventError("malformed_event", f"{where}: no signals")
    period = (start, start + duration)
    kind, power, price, unsupported = None, None, None, []
    for j, sig in enumerate(signals):
        at = f"{where}: signal {j}"
        name, typ = str(_get(sig, "signal_name", at)), str(_get(sig, "signal_type", at))
        at = f"{where}: {name} {typ}"
        if (name, typ) in _POWER_KINDS:
            if power is not None:
                raise EventError("malformed_event", f"{where}: two power signals ({kind} and {name} {typ})")
            kind = _POWER_KINDS[name, typ]
            power = _intervals(sig, period, shift_s, at)
            if kind in ("setpoint", "delta"):
                power = Intervals(power.starts, power.ends,
                                  _scale(power.values, power_exponent(sig.get("measurement"), at, default_unit)))
            bad = (power.values < 0) if kind in ("setpoint", "multiplier") else np.zeros(power.values.size, bool)
            if kind == "level":
                bad = ~np.isin(power.values, (0.0, 1.0, 2.0, 3.0))
            if kind == "percent":
                bad = power.values < -100
            if bad.any() or np.abs(power.values).max() > MAX_SITE_KW:
                i = int(np.flatnonzero(bad | (np.abs(power.values) > MAX_SITE_KW))[0])
                raise EventError("malformed_event", f"{at}: interval {i}: {power.values[i]!r} is out of range")
        elif name in _PRICE_NAMES and typ == "price":
            price = _intervals(sig, period, shift_s, at)
            m = sig.get("measurement")
            exp = _SCALE.get(str(m.get("scale") or "none"), 0) if isinstance(m, Mapping) else 0
            price = Intervals(price.starts, price.ends, _scale(price.values, exp))
            if np.abs(price.values).max() > MAX_PRICE:
                raise EventError("malformed_event", f"{at}: a price beyond ±{MAX_PRICE:g} per kWh")
        else:
            unsupported.append(f"{name} {typ}")
    if power is None and price is None:
        raise EventError("unsupported_signal", f"{where}: no signal the VEN acts on ({', '.join(unsupported)})",
                         SIGNAL_NOT_SUPPORTED)
    return Event(start_s=start, end_s=start + duration, kind=kind, power=power, price=price,
                 unsupported=tuple(unsupported), **common)


# -- the curve --------------------------------------------------------------------------------------------


def _paint(iv: Intervals, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per step between `edges`: the mean of `iv` over the part of the step it covers, and that part (0 … 1).

    A step inside one interval gets the interval's value itself, bit for bit (a signal on the site's grid
    arrives as it was sent)."""
    n = edges.size - 1
    step = edges[1] - edges[0]
    covered, integral = np.zeros(n), np.zeros(n)
    value, pieces = np.full(n, np.nan), np.zeros(n, dtype=np.int64)
    first = np.clip(np.floor((iv.starts - edges[0]) / step).astype(np.int64), 0, n)
    last = np.clip(np.ceil((iv.ends - edges[0]) / step).astype(np.int64), 0, n)
    for a, b, s, e, v in zip(first, last, iv.starts, iv.ends, iv.values, strict=True):
        if b <= a:
            continue
        lo = np.maximum(edges[a:b], s)
        hi = np.minimum(edges[a + 1:b + 1], e)
        part = np.maximum(hi - lo, 0.0)
        touched = part > 0
        covered[a:b] += part
        integral[a:b] += part * v
        pieces[a:b] += touched
        value[a:b] = np.where(touched, v, value[a:b])
    frac = np.minimum(covered / step, 1.0)
    mean = np.where(pieces == 1, value, np.divide(integral, covered, out=np.zeros(n), where=covered > 0))
    return np.where(covered > 0, mean, np.nan), frac


@dataclass
class EventBook:
    """The events opted in, over the base curve: the effective curve and price on the site's grid.

    `base` is the curve without any event (the site's own purchase: a curve file's days, or nothing —
    then a step outside every event buys 0 kW once an event has touched it, and is not published before)."""

    epoch_s: float
    step_s: float
    simple_levels: dict[int, float] = field(default_factory=dict)
    base: ReferenceCurve | None = None
    events: dict[str, Event] = field(default_factory=dict)
    _order: dict[str, int] = field(default_factory=dict)  # when each event was (last) put: the tie-break
    _n: int = 0

    def __post_init__(self) -> None:
        if self.base is None:
            self.base = ReferenceCurve(self.epoch_s, self.step_s)

    def put(self, event: Event) -> None:
        self._n += 1
        self.events[event.event_id] = event
        self._order[event.event_id] = self._n

    def remove(self, event_id: str) -> Event | None:
        self._order.pop(event_id, None)
        return self.events.pop(event_id, None)

    def overlaps(self, event: Event) -> list[str]:
        """The other events held whose spans meet `event`'s."""
        return sorted(e.event_id for e in self.events.values()
                      if e.event_id != event.event_id and e.start_s < event.end_s and event.start_s < e.end_s)

    def step_of(self, t: float) -> int:
        return math.floor((t - self.epoch_s) / self.step_s + 1e-9)

    def step_after(self, t: float) -> int:
        return math.ceil((t - self.epoch_s) / self.step_s - 1e-9)

    def _rank(self, e: Event) -> tuple[int, int]:
        return (-e.priority if e.priority > 0 else -(2**31), self._order[e.event_id])  # weakest first

    def curve(self, k0: int, k1: int) -> tuple[np.ndarray, np.ndarray]:
        """kW and price per step k0 … k1−1 (NaN where nothing is known: no base, no event)."""
        n = max(0, k1 - k0)
        edges = self.epoch_s + np.arange(k0, k0 + n + 1) * self.step_s
        kw = self.base.steps(k0, n)
        price = np.full(n, np.nan)
        for e in sorted(self.events.values(), key=self._rank):
            if e.test or e.cancelled or e.end_s <= edges[0] or e.start_s >= edges[-1]:
                continue
            if e.power is not None:
                v, frac = _paint(e.power, edges)
                under = kw
                if e.kind == "setpoint":
                    full = v
                elif e.kind == "delta":
                    full = np.maximum(under + v, 0.0)
                elif e.kind == "level":
                    full = under * np.array([self.simple_levels.get(int(x), np.nan) if x == x else np.nan for x in v])
                else:
                    full = under * (v if e.kind == "multiplier" else 1.0 + v / 100.0)
                mixed = frac * full + (1.0 - frac) * np.nan_to_num(under)
                kw = np.where(np.isnan(v), kw, np.where(frac >= 1.0, full, mixed))
            if e.price is not None:
                p, _ = _paint(e.price, edges)
                price = np.where(np.isnan(p), price, p)
        return kw, price


# -- the opt rule -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OptRule:
    """What the site can take (docs/openadr.md, "Opting in and out")."""

    capacity_kw: float  # the most the site draws: its power limit, or every EV at its station's maximum
    expected_daily_kwh: float  # what the EVs it expects take in a day
    energy_margin: float = 0.1  # an event may ask this much more energy than expected
    mode: str = "auto"  # auto: the rule below; always / never: opt in / out of everything


def opt_decision(event: Event, rule: OptRule, book: EventBook) -> tuple[bool, str]:
    """Opt in or out of `event`, and why (the log line's reason).

    auto: a test event and a price are in (nothing to deliver); a setpoint event is out when one of its
    setpoints exceeds the site's capacity, or when its energy exceeds what the EVs are expected to take on
    the days it spans (with the margin); a reduction (delta, multiplier, percent, SIMPLE) is out when the
    base curve does not cover its window (nothing to reduce from) or a SIMPLE level has no mapping."""
    if rule.mode == "always":
        return True, "opt mode 'always'"
    if rule.mode == "never":
        return False, "opt mode 'never'"
    if event.test:
        return True, "a test event: acknowledged, not applied"
    if event.power is None:
        return True, "a price only: carried on the schedule"
    if event.kind == "setpoint":
        i = int(np.argmax(event.power.values))
        peak = float(event.power.values[i])
        if peak > rule.capacity_kw * (1 + 1e-9):
            return False, (f"asks {peak:.1f} kW at {_iso(float(event.power.starts[i]))}, more than the site's "
                           f"{rule.capacity_kw:.1f} kW")
        days = max(1, math.ceil((event.end_s - event.start_s) / 86_400 - 1e-9))
        allowed = rule.expected_daily_kwh * days * (1 + rule.energy_margin)
        if event.energy_kwh() > allowed + 1e-9:
            return False, (f"asks {event.energy_kwh():.1f} kWh over {days} day(s), more than the "
                           f"{rule.expected_daily_kwh * days:.1f} kWh its EVs are expected to take "
                           f"(+{rule.energy_margin:.0%})")
        return True, f"{event.energy_kwh():.1f} kWh, at most {peak:.1f} kW: within what the site can take"
    if event.kind == "level":
        missing = sorted({int(x) for x in event.power.values} - set(book.simple_levels))
        if missing:
            return False, f"SIMPLE level {missing[0]} has no mapping (simple_levels)"
    k0, k1 = book.step_of(event.power.start), book.step_after(event.power.end)
    if not book.base.covers(k0, k1 - k0):
        return False, "a reduction, and no base curve over its window to reduce from (base_curve)"
    return True, "a reduction of the base curve: the EVs' forced charging keeps the drivers whole"
