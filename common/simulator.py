"""The in-process simulator: the fleet, its stations and the aggregator's loop in one process.

`FleetSim` follows Gymnasium's contract without depending on it: `reset()` returns the first
`Decision`, `step(action)` holds the action for one control step (its simulation steps) and
returns the summed reward and the next `Decision`. Time runs on across days; a day's trace and
summary are closed when its last control step is done.

Within a control step, an EV that plugs in between decisions is held idle until the next one,
unless it is already critical: then it charges at once and counts as forced. (A station never
commanded at all charges at full power — the fail-safe of DESIGN.md §8 — which only happens
when the aggregator is lost, never here.)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from common.config import Case, Config
from common.control import Commands, Controller
from common.fleet import Fleet
from common.policy import Decision, Policy
from common.rewards import reference_kw, reward
from common.state import feature_names

TRACE_COLUMNS: tuple[str, ...] = (
    "day", "step", "minute", "fleet_kw", "signal_kw", "n_min", "n_max", "action", "forced",
    "n_plugged", "n_charging", "reward",
)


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

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class DayTrace:
    """One day's trace columns, one entry per simulation step."""

    n_steps: int
    cols: dict[str, np.ndarray] = field(init=False)

    def __post_init__(self) -> None:
        ints = {"day", "step", "minute", "n_min", "n_max", "action", "forced", "n_plugged", "n_charging"}
        self.cols = {c: np.zeros(self.n_steps, dtype=np.int64 if c in ints else np.float64) for c in TRACE_COLUMNS}


class FleetSim:
    """One fleet, one case, simulated step by step under any policy."""

    def __init__(self, config: Config, case: Case | None = None, fleet: Fleet | None = None) -> None:
        """`fleet` replaces the default `Fleet(config)` (an instrumented one, say)."""
        self.config = config
        self.case = Case(case) if case is not None else config.case
        self.features = feature_names(self.case)
        t = config.time
        self.step_min, self.spc, self.steps_per_day = t.sim_step_min, t.steps_per_control, t.steps_per_day
        self.dt_h = self.step_min / 60.0
        self.fleet = fleet if fleet is not None else Fleet(config)
        self.expected_daily_kwh = self.fleet.params.expected_daily_kwh
        self.reference = (
            None if self.case is Case.pv else reference_kw(config, self.case, self.expected_daily_kwh)
        )
        self._pv_source = None
        if self.case is Case.pv:
            from common.pv import make_pv_source

            self._pv_source = make_pv_source(config)
        self.days: list[DaySummary] = []
        self.traces: list[dict[str, np.ndarray]] = []
        self.on_day_end: Callable[[DaySummary], None] | None = None

    # -- Gymnasium-style contract -------------------------------------------------------------

    def reset(self) -> Decision:
        self.fleet.reset()
        self.control = Controller(self.config, self.case, self.fleet.n, self.expected_daily_kwh)
        self.view = self.control.view
        self.days, self.traces = [], []
        self._begin_day(0)
        self._advance()  # nothing is due at the epoch, but the rule is the same
        self._decision = self.control.decide(self.fleet.now)
        return self._decision

    def step(self, action: int) -> tuple[Decision, float, dict]:
        """Hold `action` for one control step; return (next decision, reward, info).

        `info["day_summary"]` is set when this step closed a day.
        """
        d = self._decision
        commands = self.control.command(d, int(action))
        total = 0.0
        info: dict = {}
        for s in range(self.spc):
            if s > 0:
                self._advance()
                self.control.admit_arrivals(commands, self.fleet.now)
            total += self._charge_step(commands, d, int(action))
        if self._k == 0:
            info["day_summary"] = self._close_day()
            self._begin_day(self._day + 1)
        self._advance()
        self._decision = self.control.decide(self.fleet.now)
        return self._decision, total, info

    # -- internals ------------------------------------------------------------------------

    def _advance(self) -> None:
        """Apply the departures and arrivals due now and refresh the observation."""
        departed, _ = self.fleet.advance_events()
        self._misses += departed.misses
        self._departures += departed.count
        self._shortfall += departed.shortfall_kwh
        self.view.apply(self.fleet.report())

    def _charge_step(self, commands: Commands, d: Decision, action: int) -> float:
        k = self._k
        plugged = self.fleet.plugged
        fleet_kw = self.fleet.charge(commands.on)
        charging = self.fleet.power_kw > 0
        signal = self._pv_today[k] if self.case is Case.pv else self.reference[k]
        r = float(reward(self.case, fleet_kw, signal))
        c = self._trace.cols
        c["step"][k], c["minute"][k] = k, k * self.step_min
        c["fleet_kw"][k], c["signal_kw"][k], c["reward"][k] = fleet_kw, signal, r
        c["n_min"][k], c["n_max"][k], c["action"][k] = d.n_min, d.n_max, action
        c["forced"][k] = np.count_nonzero(charging & commands.forced)
        c["n_plugged"][k], c["n_charging"][k] = np.count_nonzero(plugged), np.count_nonzero(charging)
        if self.case is Case.pv:
            self.control.observe_pv(signal)  # the sample of this step is seen from the next on
        self.fleet.tick()
        self._k += 1
        if self._k == self.steps_per_day:
            self._k = 0
        return r

    def _begin_day(self, day: int) -> None:
        self._day, self._k = day, 0
        self._trace = DayTrace(self.steps_per_day)
        self._trace.cols["day"][:] = day
        self._misses = self._departures = 0
        self._shortfall = 0.0
        self._weather = self._forecast = None
        if self._pv_source is not None:
            pv_day = self._pv_source.day(day)
            self._pv_today = pv_day.kw
            self._weather, self._forecast = pv_day.weather_class, pv_day.forecast_class
        self.control.begin_day(day, self._forecast)

    def _close_day(self) -> DaySummary:
        c = self._trace.cols
        summary = day_summary(self.case, self._day, c, self.dt_h, self._misses, self._departures, self._shortfall,
                              self._weather, self._forecast)
        self.days.append(summary)
        self.traces.append(c)
        if self.on_day_end is not None:
            self.on_day_end(summary)
        return summary


def day_summary(case: Case, day: int, cols: dict[str, np.ndarray], dt_h: float, misses: int, departures: int,
                shortfall_kwh: float, weather: int | None = None, forecast: int | None = None) -> DaySummary:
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
        **extra,
    )


@dataclass
class SimResult:
    case: Case
    policy: str
    days: list[DaySummary]
    trace: dict[str, np.ndarray]
    expected_daily_kwh: float


def simulate(config: Config, policy: Policy, days: int, case: Case | None = None,
             on_day_end: Callable[[DaySummary], None] | None = None) -> SimResult:
    """Run `days` whole days of `case` under `policy`; the per-step trace and per-day summaries."""
    if days < 1:
        raise ValueError("days must be at least 1")
    sim = FleetSim(config, case)
    policy.reset(config, sim.case)
    decision = sim.reset()
    sim.on_day_end = on_day_end
    for _ in range(days * config.time.controls_per_day):
        decision, _, _ = sim.step(policy.act(decision))
    trace = {c: np.concatenate([t[c] for t in sim.traces]) for c in TRACE_COLUMNS}
    return SimResult(sim.case, policy.name, list(sim.days), trace, sim.expected_daily_kwh)

