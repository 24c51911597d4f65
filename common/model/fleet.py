"""The simulated fleet: the hidden physical truth (SOC, location, stays), vectorised over EVs.

Only the simulator touches this. The aggregator never sees it: it sees what the stations
report (`Fleet.report()` → `common.control.observation.FleetView`), exactly as over the bus.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from common.model.commute import (
    DaySchedule,
    EVParams,
    draw_day,
    draw_ev_params,
    initial_soc,
    work_target_soc,
)
from common.model.config import MINUTES_PER_DAY, Config
from common.model.rng import stream
from common.model.station_report import ENERGY_EPS_KWH, Report

HOME, TO_WORK, WORK, TO_HOME = 0, 1, 2, 3


@dataclass(frozen=True)
class Departures:
    """EVs that unplugged at one instant and how they left."""

    count: int
    misses: int  # left below their stay's target at or after the declared departure (the controller's)
    shortfall_kwh: float  # energy they lacked, summed
    left_early: int = 0  # left below target before their declared departure (recorded sessions: the driver's doing)
    left_early_kwh: float = 0.0  # what those lacked


NO_DEPARTURES = Departures(0, 0, 0.0, 0, 0.0)
_PLUGGED = np.array([True, False, True, False])  # by location: HOME, TO_WORK, WORK, TO_HOME
_NOBODY = np.zeros(0, dtype=np.int64)


class Events(NamedTuple):
    """The EVs (ascending indices) whose schedule has each kind of event at one minute."""

    home_departure: np.ndarray = _NOBODY
    work_arrival: np.ndarray = _NOBODY
    work_departure: np.ndarray = _NOBODY
    home_arrival: np.ndarray = _NOBODY


def events_by_minute(s: DaySchedule) -> dict[int, Events]:
    """A day's schedule as the minutes at which anything happens, each with who is due then (once per day, so a
    step finds its events by one look-up and touches only those EVs)."""
    kinds = ("home_departure", "work_arrival", "work_departure", "home_arrival")
    per_minute: dict[int, dict[str, np.ndarray]] = {}
    for kind in kinds:
        times = np.asarray(getattr(s, kind))
        order = np.argsort(times, kind="stable")  # ascending EV index within a minute
        minutes, first = np.unique(times[order], return_index=True)
        for m, idx in zip(minutes.tolist(), np.split(order, first[1:]), strict=True):
            per_minute.setdefault(m, {})[kind] = idx
    return {m: Events(**kw) for m, kw in per_minute.items()}


def draw_chargers(config: Config) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(max kW, min kW, modulating) of every EV's stations: `fleet.charge_power_kw` on/off for all, or one
    kind of `fleet.chargers` per EV, drawn by share (stream ev_params, key 4: one call of size N, so a
    fleet of 100 is the first 100 EVs of a bigger one)."""
    f, n = config.fleet, config.fleet.n_evs
    if not f.chargers:
        return np.full(n, f.charge_power_kw), np.zeros(n), np.zeros(n, dtype=bool)
    shares = np.array([c.share for c in f.chargers])
    kind = np.searchsorted(np.cumsum(shares) / shares.sum(), stream(config.seed, "ev_params", 4).random(n),
                           side="right")
    kind = np.minimum(kind, len(f.chargers) - 1)
    pick = lambda name: np.array([getattr(c, name) for c in f.chargers])[kind]  # noqa: E731
    return pick("max_power_kw").astype(float), pick("min_power_kw").astype(float), pick("modulating").astype(bool)


class Fleet:
    """N EVs commuting home → work → home, charged at their station's power (or a modulating station's
    limit) when told to."""

    def __init__(self, config: Config, params: EVParams | None = None) -> None:
        self.config = config
        self.params = params if params is not None else draw_ev_params(config)
        f = config.fleet
        self.n = config.fleet.n_evs
        self.capacity = f.battery_kwh
        self.power = f.charge_power_kw
        self.dt_h = config.time.sim_step_min / 60.0
        self.calendar = config.time.calendar()
        self._work_target = work_target_soc(config, self.params)
        self._max_power, self._min_power, self._modulating = draw_chargers(config)
        self._any_modulating = bool(self._modulating.any())
        self._max_step_kwh = self._max_power * self.dt_h  # what an on/off station gives in a step
        self._schedules: dict[int, DaySchedule] = {}
        self._events: dict[int, dict[int, Events]] = {}  # per schedule: who leaves or arrives at each minute
        self._none = np.zeros(self.n, dtype=bool)
        self._none.flags.writeable = False
        self.reset()

    @property
    def max_power_kw(self) -> np.ndarray:
        return self._max_power

    @property
    def min_power_kw(self) -> np.ndarray:
        return self._min_power

    @property
    def modulating(self) -> np.ndarray:
        return self._modulating

    def reset(self) -> None:
        self.now = 0
        self.soc = initial_soc(self.config, self.params)
        self.location = np.full(self.n, HOME, dtype=np.int8)
        self.target = np.full(self.n, self.config.commute.home_target_soc)
        self.departure = self._schedule(0).home_departure.copy()
        self.power_kw = np.zeros(self.n)
        self.left_need_kwh = np.zeros(self.n)  # what each EV's last stay lacked when it left

    def _schedule(self, day: int) -> DaySchedule:
        sched = self._schedules.get(day)
        if sched is None:
            # Keep only what can still be asked for: today and tomorrow.
            for old in [d for d in self._schedules if d < day - 1]:
                del self._schedules[old]
                del self._events[old]
            sched = self._schedules[day] = self._local(draw_day(self.config, self.params, day))
            self._events[day] = events_by_minute(sched)
        return sched

    def _local(self, s: DaySchedule) -> DaySchedule:
        """The commute's wall-clock times on the site's calendar: the identity on a day of 24 hours from its
        fixed-offset start, an hour earlier or later after a daylight-saving switch (docs/design.md §2)."""
        d, cal = s.day, self.calendar
        if cal.day_minutes(d) == MINUTES_PER_DAY and cal.day_start_min(d) == d * MINUTES_PER_DAY:
            return s
        wall = lambda a: cal.local_to_min(d, a - d * MINUTES_PER_DAY)  # noqa: E731
        return DaySchedule(d, wall(s.home_departure), wall(s.work_arrival), wall(s.work_departure),
                           wall(s.home_arrival), s.to_work_kwh, s.to_home_kwh,
                           None if s.work_declared is None else wall(s.work_declared))

    @property
    def plugged(self) -> np.ndarray:
        return _PLUGGED[self.location]

    def advance_events(self) -> tuple[Departures, np.ndarray]:
        """Apply the departures and arrivals due at `self.now`.

        Returns how the departing EVs left and the mask of EVs that plugged in just now.
        """
        t = self.now
        day = self.calendar.day_of_min(t)
        s = self._schedule(day)
        ev = self._events[day].get(t)
        if ev is None:  # most steps: nobody leaves or arrives (100 EVs: about half the day)
            return NO_DEPARTURES, self._none
        # Who is due now (index lists, ascending), of those where the event finds them: the same EVs, values and
        # sums as masks over the fleet would give, for the few due instead of every EV.
        loc = self.location
        from_home = ev.home_departure[loc[ev.home_departure] == HOME]
        from_work = ev.work_departure[loc[ev.work_departure] == WORK]
        leave = from_home if not from_work.size else from_work if not from_home.size else np.sort(
            np.concatenate([from_home, from_work]))
        short = np.maximum(self.target[leave] - self.soc[leave], 0.0) * self.capacity
        lacked = short > ENERGY_EPS_KWH
        early = lacked & (t < self.departure[leave])  # before the declared departure: the driver's (declared_error)
        missed = lacked & ~early
        self.left_need_kwh[leave] = np.where(lacked, short, 0.0)
        loc[from_home] = TO_WORK
        loc[from_work] = TO_HOME

        at_work = ev.work_arrival[loc[ev.work_arrival] == TO_WORK]
        at_home = ev.home_arrival[loc[ev.home_arrival] == TO_HOME]
        arrived = self._none
        if at_work.size:
            self.soc[at_work] = np.maximum(0.0, self.soc[at_work] - s.to_work_kwh[at_work] / self.capacity)
            loc[at_work] = WORK
            self.departure[at_work] = s.declared[at_work]
            self.target[at_work] = self._work_target[at_work]
        if at_home.size:
            tomorrow = self._schedule(day + 1)
            self.soc[at_home] = np.maximum(0.0, self.soc[at_home] - s.to_home_kwh[at_home] / self.capacity)
            loc[at_home] = HOME
            self.departure[at_home] = tomorrow.home_departure[at_home]
            self.target[at_home] = self.config.commute.home_target_soc
        if at_work.size or at_home.size:
            arrived = np.zeros(self.n, dtype=bool)
            arrived[at_work] = True
            arrived[at_home] = True
        if not leave.size:
            return NO_DEPARTURES, arrived
        departed = Departures(int(leave.size), int(np.count_nonzero(missed)), float(short[missed].sum()),
                              int(np.count_nonzero(early)), float(short[early].sum()))
        return departed, arrived

    def report(self) -> Report:
        plugged = self.plugged
        to_full = np.where(plugged, (1.0 - self.soc) * self.capacity, 0.0)
        needed = np.where(plugged, np.maximum(self.target - self.soc, 0.0) * self.capacity, self.left_need_kwh)
        to_full[to_full < ENERGY_EPS_KWH] = 0.0
        needed[needed < ENERGY_EPS_KWH] = 0.0
        return Report(
            plugged=plugged,
            departure_min=self.departure.astype(np.float64),
            energy_needed_kwh=needed,
            energy_to_full_kwh=to_full,
            max_power_kw=self._max_power,
            soc=self.soc.copy(),
            min_power_kw=self._min_power,
            modulating=self._modulating,
        )

    def charge(self, on: np.ndarray, limit_kw: np.ndarray | None = None) -> float:
        """Charge the plugged EVs in `on` for one simulation step; return fleet kW (step mean).

        An on/off station charges at its max power; a modulating one at `limit_kw` (its commanded kW limit)
        within [min, max]. An EV near full takes only what fits: energy = power × Δt, clipped at 100%.
        """
        on = on & self.plugged
        step_kwh = self._max_step_kwh
        if limit_kw is not None and self._any_modulating:
            power = np.where(self._modulating, np.clip(limit_kw, self._min_power, self._max_power), self._max_power)
            step_kwh = power * self.dt_h
        energy = np.where(on, np.minimum(step_kwh, (1.0 - self.soc) * self.capacity), 0.0)
        energy[energy < ENERGY_EPS_KWH] = 0.0
        self.soc += energy / self.capacity
        np.minimum(self.soc, 1.0, out=self.soc)
        self.power_kw = energy / self.dt_h
        return float(self.power_kw.sum())

    def tick(self) -> None:
        self.now += self.config.time.sim_step_min
