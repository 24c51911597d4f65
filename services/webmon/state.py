"""What the live page shows, folded from the bus: today's chart, the EV table, the counters, the day summaries.

`MonitorState` is fed `BusEvent`s (`services.monitor`) by one thread and read by the web app as a
full `snapshot()` (a page that connects) or a `take_delta()` (what changed since the last one, pushed
to every page). It is not thread-safe by itself: the app holds a lock around every call.

Every figure is taken from the messages as they are, read defensively: a field the sender's version
does not have, or a null, shows as unknown; flags and fallbacks are passed on whatever their keys.
What the monitor computes itself, and how:

- today's reward, PV utilisation or tracking RMSE: `common.sim.records.day_summary` over the day's
  telemetry — the very function behind `summary.json`, so a day the monitor saw whole shows the
  run's own figures;
- a day's departures, deadline misses and shortfall: the day's increase of the aggregator's
  cumulative counts (a restarted aggregator counts from 0 again: its counts are added on);
- laxity (of an EV that still needs energy): time to the declared departure less the time to deliver
  the need at the EV's power in whole simulation steps (`common.control.state.whole_steps_min`, the
  dispatcher's own rule);
- decision latency: in lockstep, a control step's tick to its ack (both on the bus); live, a
  telemetry's `time` (the decision's wall clock) to its arrival;
- fail-safe steps (lockstep): ticks that the next tick overtook without an ack.
"""

from __future__ import annotations

import itertools
import math
import statistics
import time
from collections import deque
from typing import Any

import numpy as np

from common.control.state import whole_steps_min
from common.model.config import Case, Config
from common.sim.records import day_summary
from common.wire.columns import ChargeCommandColumns, EVStatusColumns
from common.wire.messages import ChargeCommand, ChargeCommandBatch, EVStatus, EVStatusBatch, Telemetry, Tick
from services.monitor import QUIET_GAPS, BusEvent, quiet_after_s

LATENCY_KEPT = 500  # latencies the percentiles are taken over
TICKS_KEPT = 64  # ticks kept open for a late ack; older ones are settled (acked or on the fail-safe)
LIVE_SKEW_S = 3600.0  # a telemetry stamped within this of the wall clock is live (its time is the decision's)

POINT_FIELDS = ("step", "minute", "fleet_kw", "signal_kw", "n_min", "n_max", "action", "forced", "n_plugged",
                "n_charging", "reward")


def fleet_power_kw(config: Config) -> float:
    """P of the band P·n_min … P·n_max: the EVs' charging power (a mixed fleet's share-weighted mean)."""
    fleet = config.fleet
    if fleet.chargers:
        return float(sum(c.share * c.max_power_kw for c in fleet.chargers))
    return float(fleet.charge_power_kw)


def _num(x: Any) -> float | None:
    """A finite float, or None (null on the wire, NaN in a column)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _deviation(not_following: object, not_drawing: object) -> str | None:
    """The closed loop's word on a station (docs/ocpp.md): not_following, not_drawing, or None (it does as told)."""
    if not_following:
        return "not_following"
    return "not_drawing" if not_drawing else None


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def summary_row(summary: Any, steps_seen: int, steps_expected: int) -> dict:
    """A `DaySummary` for the page: its fields, how many steps the monitor saw, and whether that is all."""
    row = {k: _num(v) if isinstance(v, float) else v for k, v in summary.as_dict().items()}
    row["steps_seen"] = steps_seen
    row["partial"] = steps_seen < steps_expected
    return row


class MonitorState:
    """The page's figures for one site (see the module's doc for what is computed and how)."""

    def __init__(self, config: Config, site: str, quiet_after_s: float | None = None,
                 now: float | None = None) -> None:
        self.site = site
        self.calendar = config.time.calendar()
        self.step_min = config.time.sim_step_min
        self.steps_per_control = config.time.steps_per_control
        self.control_s = config.time.control_step_min * 60.0
        self.zone = config.time.timezone
        self.p_kw = fleet_power_kw(config)
        self.quiet_after_s = quiet_after_s
        self.started_at = time.time() if now is None else now
        self.bus = "connecting"
        self.signal: str | None = None  # "pv" or "reference", from the first telemetry
        # today's chart: one point per telemetry of the day shown
        self.chart_day: int | None = None
        self.points: list[dict] = []
        self._sent_points = 0
        self._chart_reset = True
        self.latest: dict | None = None
        self.telemetry_n = 0
        self.last_telemetry_at: float | None = None
        self._gaps: deque[float] = deque(maxlen=QUIET_GAPS)
        # day accounting
        self.days: list[dict] = []
        self._days_dirty = False
        self._closed: set[int] = set()
        self._cum: dict[str, float] | None = None  # the aggregator's cumulative counts at the last telemetry
        self._day_counts = {"departures": 0.0, "deadline_misses": 0.0, "shortfall_kwh": 0.0}
        # the EV table
        self.evs: dict[str, dict] = {}
        self._dirty_evs: set[str] = set()
        self.stations_from_statuses: set[str] = set()
        # presence, latency, fail-safe
        self.services: dict[str, dict] = {}
        self.stations: dict[str, dict] = {}
        self.latency: deque[float] = deque(maxlen=LATENCY_KEPT)
        self.latency_source: str | None = None
        self._ticks: dict[int, float] = {}  # open ticks: step → arrival
        self._acked: set[int] = set()
        self._early_acks: set[int] = set()
        self._max_tick: int | None = None
        self.failsafe_settled = 0
        self.ticks_seen = 0
        self.monitor_rejected: dict[str, int] = {}

    # -- input ------------------------------------------------------------------------------------

    def apply(self, ev: BusEvent) -> None:
        """Fold one bus event in."""
        m = ev.message
        if ev.tag == "telemetry" and isinstance(m, Telemetry):
            self.on_telemetry(m, ev.at)
        elif ev.tag == "status" and isinstance(m, EVStatus):
            self.on_status(m)
        elif ev.tag == "status_batch" and isinstance(m, EVStatusBatch):
            for s in m.statuses:
                self.on_status(s, m.gateway_id)
        elif ev.tag == "status_batch" and isinstance(m, EVStatusColumns):
            self.on_status_columns(m)
        elif ev.tag == "cmd" and isinstance(m, ChargeCommand):
            self._command(m.ev_id, m.power_kw, m.forced, m.valid_until, m.time)
        elif ev.tag == "cmd_batch" and isinstance(m, ChargeCommandBatch):
            for c in m.commands:
                self._command(c.ev_id, c.power_kw, c.forced, c.valid_until, c.time)
        elif ev.tag == "cmd_batch" and isinstance(m, ChargeCommandColumns):
            power, forced, until = m.column("power_kw").tolist(), m.column("forced").tolist(), \
                m.column("valid_until").tolist()
            for i, ev_id in enumerate(m.ev_id):
                self._command(ev_id, power[i], forced[i], until[i], m.time)
        elif ev.tag == "tick" and isinstance(m, Tick):
            self.on_tick(m, ev.at)
        elif ev.tag == "ack" and isinstance(m, Tick):
            self.on_ack(m, ev.at)
        elif ev.tag == "presence" and ev.presence is not None:
            self.on_presence(*ev.presence, at=ev.at)

    def on_telemetry(self, t: Telemetry, at: float) -> None:
        fields = t.model_dump(mode="json")
        signal = "pv" if fields.get("pv_kw") is not None else "reference"
        self.signal = self.signal or signal
        signal_kw = fields.get("pv_kw") if signal == "pv" else fields.get("reference_kw")
        if self.last_telemetry_at is not None:
            self._gaps.append(max(0.0, at - self.last_telemetry_at))
        self.last_telemetry_at = at
        self.telemetry_n += 1
        self.latest = fields
        day = int(t.day)
        _, i = self.calendar.day_step(t.step)
        if self.chart_day is not None and day > self.chart_day and self.chart_day not in self._closed:
            self._close_day()  # the day's last step never came (a restart, a lost message): close what we have
        self._count_departures(fields, first_of_run=self._cum is None and day == 0 and i == 0)
        if self.chart_day != day:
            self.chart_day, self.points, self._chart_reset = day, [], True
            self._closed.discard(day)
        point = {"step": int(t.step), "minute": int(i * self.step_min), "fleet_kw": float(t.fleet_kw),
                 "signal_kw": _num(signal_kw) or 0.0, "n_min": int(t.n_min), "n_max": int(t.n_max),
                 "action": int(t.action), "forced": int(t.forced), "n_plugged": int(t.n_plugged),
                 "n_charging": int(t.n_charging), "reward": float(t.reward), "time": float(t.time),
                 "band_min_kw": _num(fields.get("band_min_kw")), "band_max_kw": _num(fields.get("band_max_kw"))}
        self._add_point(point)
        if abs(at - t.time) < LIVE_SKEW_S and self._max_tick is None:  # live: `time` is the decision's wall clock
            self.latency.append(max(0.0, at - t.time))
            self.latency_source = "telemetry time → arrival"
        if i == self.calendar.steps_in_day(day) - 1:
            self._close_day()

    def _add_point(self, point: dict) -> None:
        if not self.points or point["step"] > self.points[-1]["step"]:
            self.points.append(point)
            return
        # A step seen again (a restarted aggregator, a replay): the newer figures replace the older.
        by_step = {p["step"]: p for p in self.points}
        by_step[point["step"]] = point
        self.points = [by_step[k] for k in sorted(by_step)]
        self._chart_reset = True

    def _count_departures(self, fields: dict, first_of_run: bool) -> None:
        cur = {k: float(fields.get(k) or 0.0) for k in self._day_counts}
        prev = self._cum
        for k, v in cur.items():
            if prev is None:
                self._day_counts[k] += v if first_of_run else 0.0  # mid-run: what came before is not today's
            elif v >= prev[k]:
                self._day_counts[k] += v - prev[k]
            else:  # a restarted aggregator counts from 0 again
                self._day_counts[k] += v
        self._cum = cur

    def spacing(self) -> int:
        """Steps between the day's telemetry: 1 in lockstep, a control step live."""
        steps = [p["step"] for p in self.points]
        gaps = [b - a for a, b in itertools.pairwise(steps) if b > a]
        return max(1, min(self.steps_per_control, int(statistics.median(gaps)))) if gaps else 1

    def _summary(self) -> Any:
        pts = self.points
        cols = {k: np.array([p[k] for p in pts], dtype=float) for k in ("signal_kw", "fleet_kw", "reward", "forced")}
        case = Case.pv if self.signal == "pv" else Case.load
        dt_h = self.step_min * self.spacing() / 60.0
        c = self._day_counts
        return day_summary(case, int(self.chart_day or 0), cols, dt_h, int(c["deadline_misses"]),
                           int(c["departures"]), float(c["shortfall_kwh"]))

    def _close_day(self) -> None:
        if self.chart_day is None or not self.points:
            return
        expected = self.calendar.steps_in_day(self.chart_day) // self.spacing()
        row = summary_row(self._summary(), len(self.points), expected)
        self.days = [d for d in self.days if d["day"] != self.chart_day] + [row]
        self._closed.add(self.chart_day)
        self._days_dirty = True
        self._day_counts = dict.fromkeys(self._day_counts, 0.0)

    def on_status(self, s: EVStatus, gateway: str | None = None) -> None:
        self._status(s.ev_id, s.station_id, gateway, s.plugged, s.departure, s.energy_needed_kwh,
                     s.energy_to_full_kwh, s.power_kw, s.max_power_kw, getattr(s, "min_power_kw", None),
                     getattr(s, "modulating", None), s.soc, s.time)

    def on_status_columns(self, m: EVStatusColumns) -> None:
        def col(name: str) -> list | None:
            if name in type(m).model_fields and getattr(m, name) is None:
                return None  # an optional column left out
            try:
                return m.column(name).tolist()
            except (AttributeError, KeyError, TypeError):  # a column this version does not have
                return None

        names = ("plugged", "departure", "energy_needed_kwh", "energy_to_full_kwh", "power_kw", "max_power_kw",
                 "min_power_kw", "modulating", "soc", "not_following", "not_drawing")
        cols = {n: col(n) for n in names}
        for i, ev_id in enumerate(m.ev_id):
            v = {n: (c[i] if c is not None else None) for n, c in cols.items()}
            self._status(ev_id, m.station_id[i], m.gateway_id, bool(v["plugged"]), _num(v["departure"]),
                         _num(v["energy_needed_kwh"]), _num(v["energy_to_full_kwh"]), _num(v["power_kw"]),
                         _num(v["max_power_kw"]), _num(v["min_power_kw"]),
                         None if v["modulating"] is None else bool(v["modulating"]), _num(v["soc"]), m.time,
                         _deviation(v["not_following"], v["not_drawing"]))

    def _row(self, ev_id: str) -> dict:
        row = self.evs.get(ev_id)
        if row is None:
            row = self.evs[ev_id] = {
                "ev_id": ev_id, "station_id": None, "gateway_id": None, "plugged": None, "soc": None,
                "energy_needed_kwh": None, "energy_to_full_kwh": None, "departure": None, "power_kw": None,
                "max_power_kw": None, "min_power_kw": None, "modulating": None, "status_time": None,
                "laxity_min": None, "overstay": False, "assumed": [], "cmd_kw": None, "forced": False,
                "valid_until": None, "cmd_time": None, "failsafe": False, "deviation": None,
            }
        self._dirty_evs.add(ev_id)
        return row

    def _status(self, ev_id: str, station_id: str, gateway: str | None, plugged: bool, departure: float | None,
                needed: float | None, to_full: float | None, power: float | None, max_power: float | None,
                min_power: float | None, modulating: bool | None, soc: float | None, t: float,
                deviation: str | None = None) -> None:
        row = self._row(ev_id)
        row.update(station_id=station_id, gateway_id=gateway, plugged=bool(plugged), soc=_num(soc),
                   deviation=deviation if plugged else None,
                   energy_needed_kwh=_num(needed), energy_to_full_kwh=_num(to_full) if plugged else None,
                   departure=_num(departure) if plugged else None, power_kw=_num(power), max_power_kw=_num(max_power),
                   min_power_kw=_num(min_power), modulating=modulating, status_time=float(t))
        self.stations_from_statuses.add(gateway or station_id)
        self._finish(row)

    def _command(self, ev_id: str, power: float, forced: bool, valid_until: float, t: float) -> None:
        row = self._row(ev_id)
        row.update(cmd_kw=float(power), forced=bool(forced), valid_until=float(valid_until), cmd_time=float(t))
        self._finish(row)

    def _finish(self, row: dict) -> None:
        """The row's derived columns: laxity, overstay, assumed values, fail-safe (at its status's time)."""
        plugged, t, dep = row["plugged"], row["status_time"], row["departure"]
        row["laxity_min"] = None
        row["overstay"] = bool(plugged and dep is not None and t is not None and dep < t)
        assumed = []
        if plugged and dep is None:
            assumed.append("departure")
        if plugged and row["energy_to_full_kwh"] is None:
            assumed.append("energy_to_full")
        row["assumed"] = assumed
        # Laxity of the EVs that still need energy: a full one is never urgent, whatever its departure.
        if plugged and dep is not None and t is not None and (row["energy_needed_kwh"] or 0.0) > 0 \
                and row["max_power_kw"] is not None:
            need_min = whole_steps_min(np.array([row["energy_needed_kwh"]]), np.array([row["max_power_kw"]]),
                                       self.step_min)[0]
            row["laxity_min"] = float((dep - t) / 60.0 - need_min)
        until = row["valid_until"]
        row["failsafe"] = bool(plugged and until is not None and t is not None and until < t)

    def on_tick(self, tick: Tick, at: float) -> None:
        self.ticks_seen += 1
        k = int(tick.step)
        self._ticks[k] = at
        if k in self._early_acks:  # its ack overtook it on the way here (the router forwards both at once)
            self._early_acks.discard(k)
            self._acked.add(k)
        self._max_tick = k if self._max_tick is None else max(self._max_tick, k)
        for old in [s for s in self._ticks if s < self._max_tick - TICKS_KEPT]:
            self.failsafe_settled += old not in self._acked
            self._ticks.pop(old)
            self._acked.discard(old)

    def on_ack(self, ack: Tick, at: float) -> None:
        k = int(ack.step)
        if k not in self._ticks:
            self._early_acks.add(k)
            if len(self._early_acks) > TICKS_KEPT:  # acks of ticks never seen (joined mid-step): forget them
                self._early_acks.discard(min(self._early_acks))
            return
        self._acked.add(k)
        _, i = self.calendar.day_step(k)
        if i % self.steps_per_control == 0 and not ack.end:  # decisions are taken at control steps
            self.latency.append(max(0.0, at - self._ticks[k]))
            self.latency_source = "tick → ack"

    def take_rejected(self, total: dict[str, int], by_site: dict[str, dict[str, int]] | None = None) -> None:
        """What this monitor refused, by reason (`MonitorFeed.rejected`; one site: `by_site` says no more)."""
        self.monitor_rejected = dict(total)

    def on_presence(self, name: str, up: bool, station: bool, at: float) -> None:
        (self.stations if station else self.services)[name] = {"up": bool(up), "since": at}

    # -- output -----------------------------------------------------------------------------------

    def failsafe_steps(self) -> int | None:
        """Lockstep steps that ran on the stations' fail-safe (None: no tick seen, e.g. live)."""
        if self._max_tick is None:
            return None
        open_missed = sum(1 for k in self._ticks if k < self._max_tick and k not in self._acked)
        return self.failsafe_settled + open_missed

    def quiet_threshold_s(self) -> float:
        if self.quiet_after_s is not None:
            return self.quiet_after_s
        return quiet_after_s(self._gaps, self.control_s)

    def status(self, now: float | None = None) -> dict:
        now = time.time() if now is None else now
        last = self.last_telemetry_at
        quiet_after = self.quiet_threshold_s()
        since = last if last is not None else self.started_at
        return {"now": now, "bus": self.bus, "last_telemetry_at": last, "started_at": self.started_at,
                "quiet_after_s": quiet_after, "quiet": now - since > quiet_after, "waiting": last is None}

    def counters(self) -> dict:
        lat = list(self.latency)
        latest = self.latest or {}
        plugged = [r for r in self.evs.values() if r["plugged"]]
        return {
            "telemetry": self.telemetry_n,
            "rejected": latest.get("rejected") or {},
            "monitor_rejected": dict(self.monitor_rejected),
            "failsafe_steps": self.failsafe_steps(),
            "ticks_seen": self.ticks_seen,
            "evs_on_failsafe": sum(1 for r in plugged if r["failsafe"]),
            "evs_known": len(self.evs),
            "evs_plugged": len(plugged),
            "latency": {"n": len(lat), "source": self.latency_source,
                        "last_ms": lat[-1] * 1000 if lat else None,
                        "p50_ms": _percentile(lat, 50) * 1000 if lat else None,
                        "p95_ms": _percentile(lat, 95) * 1000 if lat else None},
            "services": {k: v for k, v in sorted(self.services.items())},
            "closed_loop": {"not_following": list(latest.get("not_following") or []),
                            "not_drawing": list(latest.get("not_drawing") or []),
                            "fixed_kw": _num(latest.get("fixed_kw"))},
            "stations": {
                "present": sorted(k for k, v in self.stations.items() if v["up"]),
                "absent": {k: v["since"] for k, v in sorted(self.stations.items()) if not v["up"]},
                "from_statuses": len(self.stations_from_statuses),
            },
        }

    def today(self) -> dict | None:
        if not self.points:
            return None
        s = self._summary()
        return summary_row(s, len(self.points), self.calendar.steps_in_day(s.day) // self.spacing())

    def _meta(self) -> dict:
        return {"kind": "live", "site": self.site, "zone": self.zone, "step_min": self.step_min,
                "p_kw": self.p_kw, "signal": self.signal}

    def snapshot(self, now: float | None = None) -> dict:
        """Everything a page needs to draw itself (the delta stream, shared by every page, is left alone)."""
        return {**self._meta(), "chart": {"day": self.chart_day, "points": list(self.points)},
                "latest": self.latest, "today": self.today(), "days": list(self.days),
                "evs": [self.evs[k] for k in sorted(self.evs)], "counters": self.counters(),
                "status": self.status(now)}

    def take_delta(self, now: float | None = None, evs: bool = True) -> dict:
        """What changed since the last delta: new chart points (or the whole chart when the day changed),
        changed EV rows (unless not `evs`: they wait for a later delta), the small parts whole."""
        start = 0 if self._chart_reset else self._sent_points
        chart = {"day": self.chart_day, "from": start, "points": self.points[start:]}
        self._sent_points, self._chart_reset = len(self.points), False
        delta = {**self._meta(), "chart": chart, "latest": self.latest, "today": self.today(),
                 "evs": [self.evs[k] for k in sorted(self._dirty_evs)] if evs else [], "counters": self.counters(),
                 "status": self.status(now)}
        if evs:
            self._dirty_evs.clear()
        if self._days_dirty:
            delta["days"] = list(self.days)
            self._days_dirty = False
        return delta

    @property
    def dirty(self) -> bool:
        return bool(self._dirty_evs) or self._chart_reset or self._days_dirty or self._sent_points != len(self.points)
