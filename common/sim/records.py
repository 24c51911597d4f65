"""The records of a run: per-step trace columns, per-day summaries, and the recorder that fills both.

`summary.json` and `trace.csv` (`common.sim.results`) are written from these; the simulator and
the aggregator service record through the same `RunRecorder`, so their files agree byte for byte.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from common.model.config import Case

TRACE_COLUMNS: tuple[str, ...] = (
    "day", "step", "minute", "fleet_kw", "signal_kw", "n_min", "n_max", "action", "forced",
    "n_plugged", "n_charging", "reward",
)
# Critical EVs kept idle by the site's power limit (`site.max_kw`): a column of sites that have one only.
LIMIT_COLUMN = "capped"


@dataclass(frozen=True)
class DaySummary:
    """One simulated day, as reported in `summary.json` and the CLI table."""

    day: int
    reward: float
    energy_kwh: float  # into batteries
    forced: int  # EV-steps charged because the EV was critical
    deadline_misses: int
    departures: int
    shortfall_kwh: float
    pv_kwh: float | None = None
    pv_used_kwh: float | None = None
    pv_utilisation: float | None = None
    reference_kwh: float | None = None
    tracking_rmse_kw: float | None = None
    weather_class: int | None = None
    forecast_class: int | None = None
    capped: int | None = None  # EV-steps a critical EV was kept idle by the site's power limit (None: no limit)

    def as_dict(self) -> dict:
        d = asdict(self)
        if d["capped"] is None:  # a site without a limit reports as it always has (summary.json byte for byte)
            del d["capped"]
        return d


@dataclass
class DayTrace:
    """One day's trace columns, one entry per simulation step."""

    n_steps: int
    cols: dict[str, np.ndarray] = field(init=False)

    def __post_init__(self) -> None:
        ints = {"day", "step", "minute", "n_min", "n_max", "action", "forced", "n_plugged", "n_charging", "capped"}
        self.cols = {c: np.zeros(self.n_steps, dtype=np.int64 if c in ints else np.float64)
                     for c in (*TRACE_COLUMNS, LIMIT_COLUMN)}


def day_summary(case: Case, day: int, cols: dict[str, np.ndarray], dt_h: float, misses: int, departures: int,
                shortfall_kwh: float, weather: int | None = None, forecast: int | None = None,
                limited: bool = False) -> DaySummary:
    """A day's figures from its trace columns and departures (the simulator and the aggregator alike)."""
    c = cols
    extra: dict = {}
    if case is Case.pv:
        pv_kwh = float(c["signal_kw"].sum() * dt_h)
        used = float(np.minimum(c["signal_kw"], c["fleet_kw"]).sum() * dt_h)
        extra = dict(pv_kwh=pv_kwh, pv_used_kwh=used, pv_utilisation=used / pv_kwh if pv_kwh > 0 else None,
                     weather_class=weather, forecast_class=forecast)
    else:
        err = c["signal_kw"] - c["fleet_kw"]
        extra = dict(reference_kwh=float(c["signal_kw"].sum() * dt_h), tracking_rmse_kw=float(np.sqrt(np.mean(err**2))))
    return DaySummary(
        day=day, reward=float(c["reward"].sum()), energy_kwh=float(c["fleet_kw"].sum() * dt_h),
        forced=int(c["forced"].sum()), deadline_misses=misses, departures=departures, shortfall_kwh=shortfall_kwh,
        capped=int(c[LIMIT_COLUMN].sum()) if limited else None, **extra,
    )


@dataclass
class SimResult:
    case: Case
    policy: str
    days: list[DaySummary]
    trace: dict[str, np.ndarray]
    expected_daily_kwh: float | None  # the energy the references carry (None: not known, PV case)


class RunRecorder:
    """A run's records as they are made: the day being filled, then each closed day's summary and trace.

    The in-process simulator and the aggregator service record through the same calls, so their
    `summary.json` and `trace.csv` come out of one piece of code.
    """

    def __init__(self, case: Case, steps_per_day: int, step_min: int,
                 on_day_end: Callable[[DaySummary], None] | None = None, limited: bool = False) -> None:
        """`limited`: the site has a power limit, so its trace and summaries count `capped`."""
        self.case, self.steps_per_day, self.step_min = case, steps_per_day, step_min
        self.limited = limited
        self.dt_h = step_min / 60.0
        self.on_day_end = on_day_end
        self.days: list[DaySummary] = []
        self.traces: list[dict[str, np.ndarray]] = []
        self.day = -1
        self.trace: DayTrace | None = None
        self.misses = self.departures = 0
        self.shortfall_kwh = 0.0
        self.weather: int | None = None
        self.forecast: int | None = None

    def begin_day(self, day: int, weather: int | None = None, forecast: int | None = None,
                  n_steps: int | None = None) -> None:
        """Start day `day`; `n_steps` is its length in steps (23- and 25-hour days, docs/design.md §2)."""
        self.day, self.weather, self.forecast = day, weather, forecast
        self.trace = DayTrace(n_steps if n_steps is not None else self.steps_per_day)
        self.trace.cols["day"][:] = day
        self.misses = self.departures = 0
        self.shortfall_kwh = 0.0

    def departed(self, count: int, misses: int, shortfall_kwh: float) -> None:
        """EVs that left during the day being filled, and how many below their target."""
        self.departures += count
        self.misses += misses
        self.shortfall_kwh += shortfall_kwh

    def record_step(self, i: int, *, fleet_kw: float, signal_kw: float, reward: float, n_min: int, n_max: int,
                    action: int, forced: int, n_plugged: int, n_charging: int, capped: int = 0) -> None:
        """Simulation step `i` of the day (its row of `trace.csv`)."""
        assert self.trace is not None, "begin_day() first"
        c = self.trace.cols
        c["step"][i], c["minute"][i] = i, i * self.step_min
        c["fleet_kw"][i], c["signal_kw"][i], c["reward"][i] = fleet_kw, signal_kw, reward
        c["n_min"][i], c["n_max"][i], c["action"][i] = n_min, n_max, action
        c["forced"][i], c["n_plugged"][i], c["n_charging"][i] = forced, n_plugged, n_charging
        c[LIMIT_COLUMN][i] = capped

    def close_day(self) -> DaySummary:
        assert self.trace is not None, "begin_day() first"
        c = self.trace.cols
        summary = day_summary(self.case, self.day, c, self.dt_h, self.misses, self.departures, self.shortfall_kwh,
                              self.weather, self.forecast, self.limited)
        self.days.append(summary)
        self.traces.append(c)
        if self.on_day_end is not None:
            self.on_day_end(summary)
        return summary

    def trace_columns(self, skip_days: int = 0) -> dict[str, np.ndarray]:
        """The closed days' trace, concatenated (after the first `skip_days`)."""
        kept = self.traces[skip_days:]
        names = (*TRACE_COLUMNS, LIMIT_COLUMN) if self.limited else TRACE_COLUMNS
        return {c: np.concatenate([t[c] for t in kept]) if kept else np.zeros(0) for c in names}

    def result(self, policy: str, expected_daily_kwh: float | None) -> SimResult:
        return SimResult(self.case, policy, list(self.days), self.trace_columns(), expected_daily_kwh)
