"""The commute model (docs/design.md §3): who leaves when, how far they drive, what they ask for.

Each EV leaves home in the morning, drives to a workplace charger, leaves work in the evening
and drives home. Per-EV means are drawn once; each day's times and energies are drawn around
them. Every draw is one call of size N on its own named stream, so EV i's commute depends only
on (seed, i, day) — a fleet of 100 is the first 100 EVs of a fleet of 10,000.

All times are absolute simulated minutes since the epoch, on the simulation-step grid.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from common.model.config import MINUTES_PER_DAY, Config
from common.model.rng import stream

# Clamps that keep every day's four events inside that day and in order, whatever the spreads.
_EARLIEST_HOME_DEPARTURE_H = 2.0
_LATEST_HOME_DEPARTURE_H = 12.0
_LATEST_HOME_ARRIVAL_H = 23.5
# A driver's daily energy factor never drops below this (a trip always costs something).
_MIN_ENERGY_FACTOR = 0.3


@dataclass(frozen=True)
class EVParams:
    """What stays fixed about each EV: its habits and its commute. Arrays of shape (N,)."""

    home_departure_mean_min: np.ndarray
    work_departure_mean_min: np.ndarray
    trip_steps: np.ndarray  # one-way trip duration in simulation steps (>= 1)
    trip_kwh: np.ndarray  # one-way trip energy on an average day

    @property
    def n(self) -> int:
        return int(self.trip_kwh.shape[0])

    @cached_property
    def expected_daily_kwh(self) -> float:
        """Expected energy the fleet drives (and so must charge) per day: Σ round trips."""
        return float(2.0 * self.trip_kwh.sum())


@dataclass(frozen=True)
class DaySchedule:
    """One day's events per EV, absolute minutes, and the energy each trip takes."""

    day: int
    home_departure: np.ndarray
    work_arrival: np.ndarray
    work_departure: np.ndarray
    home_arrival: np.ndarray
    to_work_kwh: np.ndarray
    to_home_kwh: np.ndarray
    work_declared: np.ndarray | None = None  # the work departure declared at plug-in; None: the real one

    @property
    def declared(self) -> np.ndarray:
        return self.work_departure if self.work_declared is None else self.work_declared


def draw_ev_params(config: Config) -> EVParams:
    c, n, seed = config.commute, config.fleet.n_evs, config.seed
    step = config.time.sim_step_min
    home = c.home_departure_mean_h * 60 + c.home_departure_sd_h * 60 * stream(
        seed, "ev_params", 0
    ).standard_normal(n)
    work = c.work_departure_mean_h * 60 + c.work_departure_sd_h * 60 * stream(
        seed, "ev_params", 1
    ).standard_normal(n)
    trip_min = stream(seed, "ev_params", 2).uniform(*c.trip_min_range, size=n)
    trip_kwh = stream(seed, "ev_params", 3).uniform(*c.trip_kwh_range, size=n)
    trip_steps = np.maximum(1, np.rint(trip_min / step)).astype(np.int64)
    return EVParams(home, work, trip_steps, trip_kwh)


def _energy_factor(config: Config, name: str, *keys: int) -> np.ndarray:
    noise = stream(config.seed, name, *keys).standard_normal(config.fleet.n_evs)
    return np.maximum(_MIN_ENERGY_FACTOR, 1.0 + config.commute.energy_noise_sd * noise)


def draw_day(config: Config, params: EVParams, day: int) -> DaySchedule:
    """The events of `day` for every EV, on the simulation-step grid and in order."""
    c, n, seed, step = config.commute, config.fleet.n_evs, config.seed, config.time.sim_step_min
    start = day * MINUTES_PER_DAY
    sd = c.daily_sd_h * 60

    def on_grid(minutes: np.ndarray) -> np.ndarray:
        return (np.rint(minutes / step) * step).astype(np.int64)

    trip = params.trip_steps * step
    home_dep = on_grid(params.home_departure_mean_min + sd * stream(seed, "daily", day, 0).standard_normal(n))
    home_dep = np.clip(home_dep, _EARLIEST_HOME_DEPARTURE_H * 60, _LATEST_HOME_DEPARTURE_H * 60)
    work_arr = home_dep + trip
    work_dep = on_grid(params.work_departure_mean_min + sd * stream(seed, "daily", day, 1).standard_normal(n))
    latest_work_dep = _LATEST_HOME_ARRIVAL_H * 60 - trip
    work_dep = np.minimum(work_dep, on_grid(latest_work_dep - step / 2))
    work_dep = np.maximum(work_dep, work_arr + step)  # at least one step plugged at work
    home_arr = work_dep + trip
    declared = None
    if c.declared_error_mean_h or c.declared_error_sd_h:
        # What the driver declares at plug-in: the real departure less the error (real − declared), on the grid,
        # at least one step after the plug-in (stream daily, key 4).
        noise = stream(seed, "daily", day, 4).standard_normal(n)
        err = c.declared_error_mean_h * 60 + c.declared_error_sd_h * 60 * noise
        declared = start + np.maximum(on_grid(work_dep - err), work_arr + step)
    return DaySchedule(
        day=day,
        home_departure=start + home_dep,
        work_arrival=start + work_arr,
        work_departure=start + work_dep,
        home_arrival=start + home_arr,
        to_work_kwh=params.trip_kwh * _energy_factor(config, "daily", day, 2),
        to_home_kwh=params.trip_kwh * _energy_factor(config, "daily", day, 3),
        work_declared=declared,
    )


def initial_soc(config: Config, params: EVParams) -> np.ndarray:
    """SOC at the epoch: each EV left work full yesterday evening and drove home.

    A night that a policy with foresight meets from the purchased night energy (case 0 buys 40% of
    the day's energy, about 0.8 trips per EV, for 00:00–06:00; this night needs one trip), so day 0
    is an ordinary day rather than a catch-up of yesterday's work charge.
    """
    used = params.trip_kwh * _energy_factor(config, "initial", 1)
    return np.clip(1.0 - used / config.fleet.battery_kwh, 0.0, 1.0)


def work_target_soc(config: Config, params: EVParams) -> np.ndarray:
    """Target at work: the SOC needed to get home (an average trip) plus a margin, at most 100%."""
    need = params.trip_kwh / config.fleet.battery_kwh + config.commute.work_target_margin
    return np.minimum(1.0, need)
