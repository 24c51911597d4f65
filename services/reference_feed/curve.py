"""A purchased curve from a file: dated schedules, or a daily profile on the site's wall clock.

Formats (docs/gateways.md, "The purchased curve"):

- **CSV** `time,kW`, one row per interval, evenly spaced; a header row is optional. `time` is either
  a dated instant — epoch seconds, or ISO 8601 (`2020-11-01T13:00:00-08:00`; without an offset it
  is read in the site's zone) — each row's kW holding until the next row (the last for one more
  interval): a schedule from the first row on; or a wall-clock time `HH:MM` from `00:00`, rows
  covering the 24 hours: a daily profile, bought again every local day.
- **JSON** `{"start": <epoch s | ISO>, "step_s": <s>, "values_kw": [...]}` (a schedule; a list of
  them is applied in order), or `{"daily": {"step_min": <min>, "values_kw": [...]}}` (a profile).

A daily profile becomes one schedule per local day (`daily_schedule`): across a daylight-saving
switch the skipped hour is not bought and the repeated hour twice, as the clocks say.
"""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np

from common.control.reference import daily_schedule
from common.model.config import Calendar, ConfigError
from common.wire.messages import MAX_BATCH, MAX_SITE_KW

Schedule = tuple[float, float, list[float]]  # (start epoch s, step s, kW values)
_CLOCK = re.compile(r"^(\d{1,2}):(\d{2})$")


@dataclass
class Curve:
    """What a file holds: dated schedules (applied in order) and / or a daily profile."""

    dated: list[Schedule] = field(default_factory=list)
    daily: tuple[float, np.ndarray] | None = None  # (step in minutes, kW over 24 h from local midnight)


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def _instant(text: str | float, zone: ZoneInfo, where: str) -> float:
    if isinstance(text, int | float) and not isinstance(text, bool):
        return float(text)
    value = _number(str(text))
    if value is not None:
        return value
    try:
        dt = datetime.fromisoformat(str(text))
    except ValueError:
        raise ConfigError(f"{where}: {text!r} is neither epoch seconds nor an ISO 8601 time") from None
    return (dt if dt.tzinfo is not None else dt.replace(tzinfo=zone)).timestamp()


def _kw(values: list, where: str) -> list[float]:
    out = []
    for i, v in enumerate(values):
        x = v if isinstance(v, int | float) and not isinstance(v, bool) else _number(str(v))
        if x is None or not math.isfinite(x) or not 0 <= x <= MAX_SITE_KW:
            raise ConfigError(f"{where}[{i}]: {v!r} is not a power in kW (0 … {MAX_SITE_KW:g})")
        out.append(float(x))
    if not out:
        raise ConfigError(f"{where}: no values")
    if len(out) > MAX_BATCH:
        raise ConfigError(f"{where}: {len(out)} values, more than {MAX_BATCH}")
    return out


def _even(times: list[float], path: Path, unit: str) -> float:
    if len(times) < 2:
        raise ConfigError(f"{path}: a curve needs at least two rows (their spacing is its step)")
    step = times[1] - times[0]
    if step <= 0:
        raise ConfigError(f"{path}: row 2: times must increase")
    for i in range(2, len(times)):
        if abs(times[i] - times[i - 1] - step) > 1e-6 * max(1.0, step):
            raise ConfigError(f"{path}: row {i + 1}: rows must be evenly spaced ({step:g} {unit}), "
                              f"this one is {times[i] - times[i - 1]:g} {unit} after the previous")
    return step


def _daily(step_min: float, values: list[float], where: str) -> tuple[float, np.ndarray]:
    if step_min <= 0 or abs(len(values) * step_min - 1440.0) > 1e-6:
        raise ConfigError(f"{where}: a daily profile covers 24 h from 00:00; {len(values)} values of "
                          f"{step_min:g} min do not")
    return float(step_min), np.asarray(values)


def load_curve(path: Path, zone: ZoneInfo) -> Curve:
    """Read a curve file (CSV or JSON); a bad file raises ConfigError with one line naming what is wrong."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read the curve file {path}: {exc.strerror or exc}") from None
    if path.suffix.lower() == ".json":
        return _from_json(text, path, zone)
    if path.suffix.lower() != ".csv":
        raise ConfigError(f"the curve file {path} must end in .csv or .json")
    rows = [r for r in csv.reader(text.splitlines()) if r and any(c.strip() for c in r)]
    if rows and _number(rows[0][-1].strip()) is None:
        rows = rows[1:]  # a header
    if not rows:
        raise ConfigError(f"{path}: no rows")
    for n, r in enumerate(rows, start=1):
        if len(r) < 2:
            raise ConfigError(f"{path}: row {n}: expected 'time,kW'")
    values = _kw([r[1].strip() for r in rows], f"{path}: kW")
    first = rows[0][0].strip()
    if _CLOCK.match(first):
        minutes = []
        for n, r in enumerate(rows, start=1):
            m = _CLOCK.match(r[0].strip())
            if not m or int(m[1]) > 23 or int(m[2]) > 59:
                raise ConfigError(f"{path}: row {n}: {r[0]!r} is not a wall-clock time HH:MM")
            minutes.append(int(m[1]) * 60 + int(m[2]))
        if minutes[0] != 0:
            raise ConfigError(f"{path}: a daily profile starts at 00:00, not {first}")
        return Curve(daily=_daily(_even([float(x) for x in minutes], path, "min"), values, str(path)))
    times = [_instant(r[0].strip(), zone, f"{path}: row {n}") for n, r in enumerate(rows, start=1)]
    step = _even(times, path, "s")
    return Curve(dated=[(times[0], step, values)])


def _from_json(text: str, path: Path, zone: ZoneInfo) -> Curve:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: invalid JSON: {exc.msg} at line {exc.lineno}") from None
    items = data if isinstance(data, list) else [data]
    curve = Curve()
    for i, item in enumerate(items):
        where = f"{path}: [{i}]" if isinstance(data, list) else str(path)
        if not isinstance(item, dict):
            raise ConfigError(f"{where}: expected an object")
        if "daily" in item:
            d = item["daily"]
            if not isinstance(d, dict) or set(d) != {"step_min", "values_kw"}:
                raise ConfigError(f"{where}: daily: expected {{'step_min': …, 'values_kw': [...]}}")
            curve.daily = _daily(float(d["step_min"]), _kw(list(d["values_kw"]), f"{where}: daily.values_kw"), where)
            continue
        if set(item) != {"start", "step_s", "values_kw"}:
            raise ConfigError(f"{where}: expected the keys start, step_s, values_kw (or daily)")
        step = item["step_s"]
        if not isinstance(step, int | float) or isinstance(step, bool) or not 0 < step <= 86_400:
            raise ConfigError(f"{where}: step_s: {step!r} is not a step in seconds (0 … 86400]")
        if not isinstance(item["values_kw"], list):
            raise ConfigError(f"{where}: values_kw: expected a list")
        curve.dated.append((_instant(item["start"], zone, f"{where}: start"), float(step),
                            _kw(item["values_kw"], f"{where}: values_kw")))
    return curve


class CurveFeeder:
    """The schedules a curve gives as time passes: its daily profile day by day, its dated schedules over it.

    `due(now_s)` returns what has not been handed out yet, in the order to apply it: for a profile, every
    local day from the one containing `now_s` to `days_ahead` days after it (today and tomorrow by
    default: the controller looks 24 h ahead); then the dated schedules — all of them the first time, and
    again those over a profile day handed out later, so that a dated schedule always wins over the profile.
    """

    def __init__(self, curve: Curve, calendar: Calendar, days_ahead: int = 1) -> None:
        self.curve, self.calendar, self.days_ahead = curve, calendar, days_ahead
        self._dated_done = False
        self._days_done: set[int] = set()

    def due(self, now_s: float) -> list[Schedule]:
        out: list[Schedule] = []
        spans: list[tuple[float, float]] = []  # the profile days handed out now
        if self.curve.daily is not None:
            step_min, profile = self.curve.daily
            today = self.calendar.day_of_min((now_s - self.calendar.epoch_s) / 60.0)
            for d in range(today, today + self.days_ahead + 1):
                if d not in self._days_done:
                    start, step, values = daily_schedule(self.calendar, profile, step_min, d, 1)
                    out.append((start, step, values.tolist()))
                    spans.append((start, start + step * values.size))
                    self._days_done.add(d)
            self._days_done = {d for d in self._days_done if d >= today - 1}
        for start, step, values in self.curve.dated:
            end = start + step * len(values)
            if not self._dated_done or any(start < b and a < end for a, b in spans):
                out.append((start, step, values))
        self._dated_done = True
        return out
