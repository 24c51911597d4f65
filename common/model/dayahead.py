"""What a replayed site knows the day before: its purchased curve and its PV plant (docs/design.md §9.7).

An operator buys tomorrow's energy today, from what the site's drivers did on earlier days; nobody
knows tomorrow's sessions. So the load and ramp curves of a sessions replay are built from the site's
history only (`SessionTable`, the file's sessions before and during the replay):

- **Known by then.** Day `d`'s curve reads the sessions that had really left before day `d` began,
  arrived within the `fleet.sessions_history_days` days before it (28: four weeks) and on a day of the
  file (days before the file's first session are unknown, not empty).
- **The same kind of day.** Weekdays (Monday to Friday) from weekdays, weekends from weekends; a window
  without a day of its kind takes every day of the window; a window without any day buys nothing
  (`no_history` says which days).
- **Where the site's meter read it.** Each session's energy — what it takes charged at once: its request
  within what its station gives over its real stay (`SessionTable.taken_kwh`) — is put where a meter
  would have read it with the stay charged at once, at its station's full power from the plug-in until
  the energy is in (`fleet.sessions_profile = "at_once"`, the default), or spread evenly over the real
  stay (`"stay"`), on the wall clock of its day. The curve is the mean of these days' profiles: it buys
  the energy the site's drivers took, when they took it, and nothing where the site has had nobody
  plugged in.

The ramp case offers its ramp-down on the same curve: `ramp.drop_fraction` of it over the drop window,
the energy taken out spread over the rest of the day in proportion (the day buys what the load case
buys).

**The PV plant** of a replay (`site_plant_kwp`, when `pv.plant_kwp` is not set) is sized as the paper's
is: a plant whose expected daily energy stands to the energy the fleet takes where the plant is as the
paper's 50 kWp stands to its fleet's 100 EVs (their charge at work: half their round trips, §5.3),
`paper_pv_ratio`. The site's daily energy is the mean over the `sessions_history_days` days before the
replay (or its first such days when the file holds fewer than a week before it); the plant's expected
yield is that of the replayed dates (`common.model.pv.expected_daily_kwh_per_kwp`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from common.model.config import Case, Config
from common.model.history import SessionTable

MIN_HISTORY_DAYS = 7  # fewer observed days than this before the replay: size the plant on its first days
_PROFILES: dict[str, dict[int, tuple[np.ndarray, bool]]] = {}


def weekend(config: Config, d: int) -> bool:
    """Whether local day `d` is a Saturday or a Sunday (the other kind of day)."""
    return config.time.calendar().date_of(d).weekday() >= 5


def _first_day(config: Config, table: SessionTable) -> int:
    """The local day of the file's first session (days before it are unknown)."""
    return config.time.calendar().day_of_min(float(table.arrive_min.min())) if table.n else 0


def _day_profile(config: Config, table: SessionTable, known: np.ndarray, k: int) -> np.ndarray:
    """The kW per wall-clock step of local day `k` of the sessions `known`, each spread over its real stay."""
    cal = config.time.calendar()
    step, spd = config.time.sim_step_min, config.time.steps_per_day
    lo_day, hi_day = cal.day_start_min(k), cal.day_start_min(k + 1)
    sel = known & (table.arrive_min < hi_day) & (table.depart_min > lo_day)
    arr, dep, taken = table.arrive_min[sel], table.depart_min[sel], table.taken_kwh[sel]
    if config.fleet.sessions_profile == "at_once":  # the meter's reading: full power from plug-in until it is in
        dep = np.minimum(dep, arr + 60.0 * taken / np.maximum(table.max_kw[sel], 1e-9))
        took = dep > arr  # a stay that took nothing reads nothing
        arr, dep, taken = arr[took], dep[took], taken[took]
    kw = taken / ((dep - arr) / 60.0)
    lo = lo_day + np.arange(cal.steps_in_day(k)) * step
    overlap = np.clip(np.minimum(lo[None, :] + step, dep[:, None]) - np.maximum(lo[None, :], arr[:, None]), 0, None)
    per_step = (kw[:, None] * overlap / step).sum(axis=0)
    wall = cal.local_steps(k)  # a day across a switch: the hour read twice is averaged, the one skipped is 0
    count = np.bincount(wall, minlength=spd)
    total = np.bincount(wall, weights=per_step, minlength=spd)
    return np.divide(total, count, out=np.zeros(spd), where=count > 0)


def _window(config: Config, table: SessionTable, d: int) -> tuple[list[int], bool]:
    """The earlier days day `d`'s curve reads, and whether they are of its kind."""
    first = _first_day(config, table)
    days = [k for k in range(d - config.fleet.sessions_history_days, d) if k >= first]
    kind = [k for k in days if weekend(config, k) == weekend(config, d)]
    return (kind, True) if kind else (days, False)


def day_ahead_profile(config: Config, table: SessionTable, d: int) -> np.ndarray:
    """The load case's purchased kW per wall-clock step of local day `d` (`steps_per_day` values), from the
    sessions of `table` known before it began (module docstring)."""
    return _profile(config, table, d)[0]


def _profile(config: Config, table: SessionTable, d: int) -> tuple[np.ndarray, bool]:
    key = config.model_dump_json()
    cache = _PROFILES.setdefault(key, {})
    if len(_PROFILES) > 8:
        _PROFILES.clear()
        cache = _PROFILES.setdefault(key, {})
    if d not in cache:
        days, _ = _window(config, table, d)
        known = table.depart_min <= config.time.calendar().day_start_min(d)
        if days:
            profile = np.mean([_day_profile(config, table, known, k) for k in days], axis=0)
        else:
            profile = np.zeros(config.time.steps_per_day)
        cache[d] = (profile, bool(days))
    return cache[d]


def no_history(config: Config, table: SessionTable, days: range) -> list[int]:
    """The days of `days` whose window holds no earlier day of the file: they buy nothing."""
    return [d for d in days if not _profile(config, table, d)[1]]


def case_profile(config: Config, table: SessionTable, case: Case, d: int) -> np.ndarray:
    """Day `d`'s curve of a tracking case on the wall clock: the day-ahead profile, or for the ramp case the
    same with its ramp-down (module docstring)."""
    profile = day_ahead_profile(config, table, d)
    if Case(case) is Case.load:
        return profile
    if Case(case) is not Case.ramp:
        raise ValueError(f"case {Case(case).value!r} has no reference curve")
    r = config.ramp
    step = config.time.sim_step_min
    start = np.arange(profile.size) * step
    inside = np.clip(np.minimum(start + step, r.drop_end_h * 60) - np.maximum(start, r.drop_start_h * 60), 0, step)
    scale = 1.0 - (1.0 - r.drop_fraction) * inside / step
    shaped = profile * scale
    total, kept = profile.sum(), shaped.sum()
    return shaped * (total / kept) if kept > 0 else shaped


def expected_daily_kwh(config: Config, table: SessionTable, days: int) -> float:
    """The mean energy of the day-ahead curves over local days 0 … `days` − 1 (the label of `summary.json`)."""
    if days <= 0:
        return 0.0
    step_h = config.time.sim_step_min / 60.0
    return float(np.mean([day_ahead_profile(config, table, d).sum() * step_h for d in range(days)]))


@dataclass(frozen=True)
class SiteDemand:
    """The site's daily energy the plant is sized on: its mean, over which days."""

    kwh_per_day: float
    first_day: int
    days: int


def site_demand(config: Config, table: SessionTable) -> SiteDemand:
    """The mean daily energy the site's drivers took (by the day they arrived) over the `sessions_history_days`
    days before the replay, or over its first such days when the file holds fewer than a week before it."""
    cal = config.time.calendar()
    w = config.fleet.sessions_history_days
    first = _first_day(config, table)
    before = [k for k in range(-w, 0) if k >= first]
    days = before if len(before) >= MIN_HISTORY_DAYS else list(range(0, w))
    day_of = np.array([cal.day_of_min(float(m)) for m in table.arrive_min], dtype=np.int64)
    taken = table.taken_kwh
    per_day = [float(taken[day_of == k].sum()) for k in days]
    return SiteDemand(float(np.mean(per_day)) if per_day else 0.0, days[0] if days else 0, len(days))


@lru_cache(maxsize=1)
def paper_pv_ratio() -> float:
    """The paper's plant against its fleet: expected daily PV of the default plant (50 kWp for 100 EVs, over
    the 75 default days from 1 April) over the energy the fleet takes at work, where the plant is (half its
    round trips: the morning trip's energy)."""
    from common.model.commute import draw_ev_params
    from common.model.pv import expected_daily_kwh_per_kwp

    cfg = Config()
    at_work = draw_ev_params(cfg).expected_daily_kwh / 2.0
    kwp = cfg.pv.plant_size_kwp(cfg.fleet.n_evs)
    return kwp * expected_daily_kwh_per_kwp(cfg, range(75)) / at_work


def site_plant_kwp(config: Config, table: SessionTable) -> float:
    """The replay's PV plant, kWp, sized on the site's demand at the paper's ratio (module docstring)."""
    from common.model.pv import expected_daily_kwh_per_kwp

    demand = site_demand(config, table)
    per_kwp = expected_daily_kwh_per_kwp(config, range(config.fleet.sessions_history_days))
    if per_kwp <= 0 or demand.kwh_per_day <= 0:
        return 0.0
    return round(paper_pv_ratio() * demand.kwh_per_day / per_kwp, 2)
