"""The departure a site believes, beside the one its drivers declared (docs/design.md §9.7).

Half the drivers of a real workplace leave before the departure they declared. A controller that plans
with the declaration alone gives the power to the wrong cars: least laxity ranks an early leaver as
patient, and it leaves short. A driver model (`common.learn.drivers`) predicts, at plug-in, the
distribution of each stay's real length from what is known then (`StayFacts`: arrival time, day of
the week, declared departure and request, station, driver); this module turns it into the departure
dispatch plans with:

- **Planned departure.** The `quantile` q of the stay's predicted length *given that the EV is still
  plugged now*: with F the predicted distribution (piecewise linear between its quantiles) and u the
  time since plug-in, the length x with F(x) = F(u) + q (1 − F(u)). So a belief that has passed moves
  on with the EV instead of making it due at once, and the site's view of a stay sharpens as it lasts.
- **Never later than declared.** The planned departure is at most the declared one, and at least now.
  Dispatch charges a critical EV at once and the least laxity first, so planning a stay earlier only
  serves it earlier: a driver who stays to the declared departure is never left short by the
  controller (the promise stays the declared one; misses and early leaves are still measured against
  it, `services/aggregator/stays.py`).
- **Leaving energy.** `leaving_kwh(h)`: the energy the plugged EVs still need, weighted by the chance
  each leaves within `h` hours (given it is here now): what the learner is shown of the energy at risk.

The view holds both departures (`FleetView.declared_min`, `departure_min` the planned one) and what was
known at each stay's plug-in (`arrived_min`, `first_need_kwh`, `station_id`, `driver_id`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from common.control.observation import FleetView
from common.model.config import Calendar
from common.model.driver_ids import token_key

# The learner's inputs from the driver model (docs/design.md §4.1, §9.7): the energy likely to leave within the
# next hours, and the energy drivers are expected to bring in the next hours and until midnight.
LEAVING_HOURS: tuple[float, ...] = (1.0, 2.0, 4.0)
ARRIVING_HOURS: tuple[float, ...] = (2.0,)
DRIVER_FEATURES: tuple[str, ...] = (tuple(f"leaving_{h:g}h_kwh" for h in LEAVING_HOURS)
                                    + tuple(f"arriving_{h:g}h_kwh" for h in ARRIVING_HOURS) + ("arriving_rest_kwh",))


@dataclass(frozen=True)
class StayFacts:
    """What is known of stays when they plug in, one entry per stay (the driver model's input)."""

    arrival_min: np.ndarray  # simulated minute of the plug-in (which day: not an input, it tells folds apart)
    arrival_h: np.ndarray  # local wall-clock hour of the plug-in
    weekday: np.ndarray  # 0 Monday … 6 Sunday
    declared_h: np.ndarray  # declared stay (declared departure − plug-in), hours
    request_kwh: np.ndarray  # the energy asked for
    station: list[str | None]
    driver: list[str | None]  # the driver's id or token, where known

    @property
    def n(self) -> int:
        return int(self.arrival_h.size)


def stay_facts(calendar: Calendar, arrival_min: np.ndarray, declared_min: np.ndarray, request_kwh: np.ndarray,
               station: list[str | None], driver: list[str | None]) -> StayFacts:
    """`StayFacts` of stays plugged in at simulated minutes `arrival_min` (the site's local time). Drivers are
    compared in lower case (`common.model.driver_ids`): a status from another gateway may name one in either."""
    arrival = np.asarray(arrival_min, dtype=np.float64)
    days = [calendar.day_of_min(float(m)) for m in arrival.tolist()]
    hour = np.array([calendar.minute_of_day(float(m)) / 60.0 for m in arrival.tolist()], dtype=np.float64)
    weekday = np.array([calendar.date_of(d).weekday() for d in days], dtype=np.float64)
    return StayFacts(arrival, hour.reshape(arrival.shape), weekday.reshape(arrival.shape),
                     (np.asarray(declared_min, dtype=np.float64) - arrival) / 60.0,
                     np.asarray(request_kwh, dtype=np.float64), list(station),
                     [None if d is None else token_key(d) for d in driver])


class StayPredictor(Protocol):
    """A driver model as control reads it: quantiles of each stay's real length, and when drivers arrive."""

    levels: tuple[float, ...]

    def stay_quantiles(self, facts: StayFacts) -> np.ndarray:
        """(stays, levels) hours of stay at `levels`, non-decreasing along each row."""
        ...

    def arrivals_kwh(self) -> np.ndarray:
        """(2, 24): the energy drivers ask for when they plug in, by local hour, on a weekday (row 0) and a
        weekend day (row 1), kWh per hour on average."""
        ...


def arriving_kwh(profile: np.ndarray, weekend: bool, from_h: float, to_h: float) -> float:
    """The energy of an hourly profile (`StayPredictor.arrivals_kwh`) between two wall-clock hours of a day."""
    return float(_hourly_energy(profile, weekend, np.array([from_h]), np.array([to_h]))[0])


def _hourly_energy(profile: np.ndarray, weekend: bool, from_h: np.ndarray, to_h: np.ndarray) -> np.ndarray:
    """Per span [from_h[i], to_h[i]] of wall-clock hours (cut at midnight), the energy of the profile's row."""
    row = np.asarray(profile, dtype=np.float64)[1 if weekend else 0]
    lo = np.arange(24.0)
    overlap = np.clip(np.minimum(lo[None, :] + 1.0, np.minimum(to_h, 24.0)[:, None])
                      - np.maximum(lo[None, :], from_h[:, None]), 0.0, 1.0)
    return overlap @ row


def _interp_rows(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Row-wise linear interpolation: for each row i, the value at x[i] of the curve (xp[i], fp[i]) (xp
    non-decreasing; clamped at both ends)."""
    k = np.clip((xp <= x[:, None]).sum(axis=1), 1, xp.shape[1] - 1)
    rows = np.arange(x.size)
    x0, x1 = xp[rows, k - 1], xp[rows, k]
    f0, f1 = fp[rows, k - 1], fp[rows, k]
    w = np.divide(x - x0, x1 - x0, out=np.ones_like(x), where=x1 > x0)
    return f0 + np.clip(w, 0.0, 1.0) * (f1 - f0)


class DepartureBeliefs:
    """Per EV slot of a view, the predicted stay of the EV plugged there and the departure dispatch plans with."""

    def __init__(self, predictor: StayPredictor, quantile: float, calendar: Calendar, n: int,
                 priority_quantile: float | None = None) -> None:
        for q in (quantile, priority_quantile):
            if q is not None and not 0.0 < q < 1.0:
                raise ValueError(f"a planning quantile must be in (0, 1), not {q}")
        self.predictor, self.quantile, self.calendar = predictor, float(quantile), calendar
        self.priority_quantile = None if priority_quantile is None else float(priority_quantile)
        levels = np.asarray(predictor.levels, dtype=np.float64)
        if levels.ndim != 1 or levels.size < 2 or np.any(np.diff(levels) <= 0) or levels[0] <= 0 or levels[-1] >= 1:
            raise ValueError("a driver model's levels must increase strictly inside (0, 1)")
        self.levels = np.concatenate([[0.0], levels, [1.0]])
        self.hours = np.zeros((n, self.levels.size))  # per slot: stay hours at `levels` (with both ends)
        self.stay_no = np.zeros(n, dtype=np.int64)  # the view's stay each row belongs to (0: none yet)

    def grow(self, n: int) -> None:
        m = self.stay_no.size
        if n > m:
            self.hours = np.vstack([self.hours, np.zeros((n - m, self.levels.size))])
            self.stay_no = np.concatenate([self.stay_no, np.zeros(n - m, dtype=np.int64)])

    def _known(self, view: FleetView) -> np.ndarray:
        """Plugged slots whose stay has a prediction (an EV whose plug-in time is unknown has none)."""
        n = min(view.n, self.stay_no.size)
        out = np.zeros(view.n, dtype=bool)
        out[:n] = view.plugged[:n] & view.known[:n] & (view.stay_no[:n] == self.stay_no[:n]) & (self.stay_no[:n] > 0)
        return out

    def refresh(self, view: FleetView) -> None:
        """Predict the stays that began since the last call (one batch)."""
        self.grow(view.n)
        new = np.flatnonzero(view.plugged & view.known & (view.stay_no != self.stay_no) & ~np.isnan(view.arrived_min))
        if new.size == 0:
            return
        facts = stay_facts(self.calendar, view.arrived_min[new], view.declared_min[new], view.first_need_kwh[new],
                           [view.station_id[i] for i in new.tolist()], [view.driver_id[i] for i in new.tolist()])
        q = np.maximum.accumulate(np.maximum(np.asarray(self.predictor.stay_quantiles(facts), dtype=np.float64),
                                             0.0), axis=1)
        lv = self.levels[1:-1]
        slope = np.divide(q[:, 1] - q[:, 0], lv[1] - lv[0])
        low = np.maximum(0.0, q[:, 0] - slope * lv[0])
        high = np.maximum(q[:, -1], facts.declared_h)  # beyond the top level: up to the promise
        self.hours[new] = np.column_stack([low, q, high])
        self.stay_no[new] = view.stay_no[new]

    def planned(self, view: FleetView, now_min: float, quantile: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(slots with a belief, their planned departures in simulated minutes): the `quantile` (default the
        planning one) of the stay's length given it lasted until now, within [now, declared]."""
        idx = np.flatnonzero(self._known(view))
        if idx.size == 0:
            return idx, np.zeros(0)
        q = self.quantile if quantile is None else quantile
        elapsed = (now_min - view.arrived_min[idx]) / 60.0
        hours = self.hours[idx]
        f_now = _interp_rows(elapsed, hours, np.broadcast_to(self.levels, hours.shape))
        tau = f_now + q * (1.0 - f_now)
        length = _interp_rows(tau, np.broadcast_to(self.levels, hours.shape), hours)
        planned = np.clip(view.arrived_min[idx] + 60.0 * length, now_min, view.declared_min[idx])
        return idx, planned

    def features(self, view: FleetView, now_min: float) -> list[float]:
        """The `DRIVER_FEATURES` at `now_min`: the leaving energies, then the arriving ones."""
        cal = self.calendar
        hour = cal.minute_of_day(now_min) / 60.0
        weekend = cal.date_of(cal.day_of_min(now_min)).weekday() >= 5
        profile = self.predictor.arrivals_kwh()
        arriving = [arriving_kwh(profile, weekend, hour, hour + h) for h in ARRIVING_HOURS]
        return self.leaving_kwh(view, now_min) + arriving + [arriving_kwh(profile, weekend, hour, 24.0)]

    def arrivals_ahead(self, now_min: float, steps: int, step_min: int) -> np.ndarray:
        """kWh the drivers are expected to bring in each of the next `steps` simulation steps (`arrivals_kwh` of
        today's kind of day, by the wall-clock hour each step covers; a step past midnight brings nothing)."""
        cal = self.calendar
        hour = cal.minute_of_day(now_min) / 60.0
        weekend = cal.date_of(cal.day_of_min(now_min)).weekday() >= 5
        start = hour + np.arange(steps) * step_min / 60.0
        return _hourly_energy(self.predictor.arrivals_kwh(), weekend, start, start + step_min / 60.0)

    def leaving_kwh(self, view: FleetView, now_min: float, within_h: tuple[float, ...] = LEAVING_HOURS) -> list[float]:
        """For each of `within_h`: Σ over plugged EVs of the energy each still needs × the chance it leaves within
        that many hours, given it is here now (declared departures where there is no belief)."""
        plugged = view.plugged & view.known
        known = self._known(view)
        need = view.energy_needed_kwh
        out = []
        idx = np.flatnonzero(known)
        rest = plugged & ~known
        elapsed = (now_min - view.arrived_min[idx]) / 60.0
        hours = self.hours[idx]
        lv = np.broadcast_to(self.levels, hours.shape)
        f_now = _interp_rows(elapsed, hours, lv)
        for h in within_h:
            f_then = _interp_rows(elapsed + h, hours, lv)
            p = np.divide(f_then - f_now, 1.0 - f_now, out=np.ones_like(f_now), where=f_now < 1.0)
            declared = rest & (view.declared_min <= now_min + 60.0 * h)
            out.append(float((need[idx] * np.clip(p, 0.0, 1.0)).sum() + need[declared].sum()))
        return out
