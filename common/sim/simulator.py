"""The in-process simulator: the fleet, its stations and the aggregator's loop in one process.

`FleetSim` has the simulator's own step interface, shaped for the training loop rather than for
Gymnasium: `reset()` returns the first `Decision` (the state with its feasible set and the
observation behind it) and `step(action)` holds the action for one control step (its simulation
steps) and returns `(next decision, reward, info)`. `common.sim.env.EVFleetEnv` wraps it in
Gymnasium's `Env` contract. Time runs on across days; a day's trace and summary are closed when
its last control step is done.

Within a control step, an EV that plugs in between decisions is held idle until the next one,
unless it is already critical: then it charges at once and counts as forced. (A station never
commanded at all charges at full power — the fail-safe of docs/design.md §8 — which only happens
when the aggregator is lost, never here.)
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from common.control.beliefs import DepartureBeliefs, StayPredictor
from common.control.controller import Commands, Controller
from common.control.policy import Decision, Policy
from common.control.reference import ReferenceCurve, daily_schedule
from common.control.state import feature_names
from common.model import dayahead
from common.model.commute import draw_ev_params
from common.model.config import Case, Config
from common.model.fleet import Fleet
from common.model.recorded import RecordedSignals
from common.model.rewards import reference_kw, step_reward
from common.model.sessions import SessionFleet, build_replay, make_fleet
from common.sim.records import DaySummary, RunRecorder, SimResult


def simulated_daily_kwh(config: Config) -> float:
    """The simulated fleet's expected daily energy `E` (docs/design.md §5): what its references carry.

    It comes from the commute model's hidden trip draws, which only the simulator side may read;
    the aggregator is handed the number (or, at a real site, the purchased curve itself). A sessions replay's
    is the mean energy of its days' references: bought the day before from the site's earlier days (§9.7), or
    with `fleet.sessions_reference = "declared"` each day's own declared requests (§9.6).
    """
    if config.fleet.source == "sessions":
        replay = build_replay(config)
        if config.fleet.sessions_reference == "day_ahead":
            assert replay.history is not None
            return dayahead.expected_daily_kwh(config, replay.history, replay.params.daily_kwh.size)
        return replay.params.expected_daily_kwh
    return draw_ev_params(config).expected_daily_kwh


# Days of the purchased curve the simulator side hands out ahead of the day being simulated: the
# controller looks 24 h ahead, so today and tomorrow must be known, whichever step it is.
REFERENCE_DAYS_AHEAD = 2


def simulated_reference(config: Config, case: Case, first_day: int, days: int,
                        expected_daily_kwh: float | None = None) -> tuple[float, float, np.ndarray]:
    """The simulated site's purchased curve over local days `first_day` … `first_day + days − 1`, as one
    schedule (start epoch s, step s, kW per step): the case's reference (docs/design.md §5.2) carrying the
    simulated fleet's `E`, on the site's wall clock. What the simulator side publishes on the bus
    (`evfleet/<site>/reference`) and hands the in-process controller, through the same `ReferenceCurve`."""
    if config.fleet.source == "sessions":  # bought the day before (§9.7), or each day's declared requests (§9.6)
        cal, step = config.time.calendar(), config.time.sim_step_min
        replay = build_replay(config)
        if config.fleet.sessions_reference == "day_ahead":
            assert replay.history is not None
            profiles = [dayahead.case_profile(config, replay.history, Case(case), d)
                        for d in range(first_day, first_day + days)]
        else:
            params = replay.params
            profiles = [reference_kw(config, Case(case), params.day_kwh(d)) for d in range(first_day, first_day + days)]
        parts = [daily_schedule(cal, p, step, d, 1) for d, p in zip(range(first_day, first_day + days), profiles,
                                                                     strict=True)]
        return parts[0][0], parts[0][1], np.concatenate([p[2] for p in parts])
    e = simulated_daily_kwh(config) if expected_daily_kwh is None else expected_daily_kwh
    return daily_schedule(config.time.calendar(), reference_kw(config, Case(case), e), config.time.sim_step_min,
                          first_day, days)


class FleetSim:
    """One fleet, one case, simulated step by step under any policy."""

    def __init__(self, config: Config, case: Case | None = None, fleet: Fleet | SessionFleet | None = None,
                 drivers: StayPredictor | None = None, signals: RecordedSignals | None = None) -> None:
        """`fleet` replaces the default `make_fleet(config)`: the commute's `Fleet` or a sessions replay
        (`fleet.source`), or an instrumented one. `drivers`: a driver model the controller plans departures with
        (`config.drivers.quantile`, docs/design.md §9.7); None: the declared departures. `signals`: the purchased
        curve and PV a site really had (`common.model.recorded`, §9.8) instead of the simulated ones."""
        self.config = config
        self.signals = signals
        self.drivers = drivers
        self.case = Case(case) if case is not None else config.case
        self.features = feature_names(self.case)
        t = config.time
        self.step_min, self.spc, self.steps_per_day = t.sim_step_min, t.steps_per_control, t.steps_per_day
        self.dt_h = self.step_min / 60.0
        self.fleet = fleet if fleet is not None else make_fleet(config)
        self.calendar = config.time.calendar()
        # == simulated_daily_kwh(config); a replay's is its references' (the day-ahead curves, §9.7)
        self.expected_daily_kwh = (simulated_daily_kwh(config) if isinstance(self.fleet, SessionFleet)
                                   else self.fleet.params.expected_daily_kwh)
        # The day's purchased curve on the wall clock (the truth the rewards use), and what the controller is given.
        self.reference = (
            None if self.case is Case.pv else reference_kw(config, self.case, self.expected_daily_kwh)
        )
        self.curve: ReferenceCurve | None = None
        self._pv_source = None
        if self.case is Case.pv:
            from common.model.pv import make_pv_source

            self._pv_source = signals if signals is not None else make_pv_source(config)
        self.records = RunRecorder(self.case, self.steps_per_day, self.step_min,
                                   limited=config.site.max_kw is not None)

    @property
    def days(self) -> list[DaySummary]:
        return self.records.days

    @property
    def traces(self) -> list[dict[str, np.ndarray]]:
        return self.records.traces

    @property
    def on_day_end(self) -> Callable[[DaySummary], None] | None:
        return self.records.on_day_end

    @on_day_end.setter
    def on_day_end(self, callback: Callable[[DaySummary], None] | None) -> None:
        self.records.on_day_end = callback

    # -- the step interface -------------------------------------------------------------------

    def reset(self) -> Decision:
        self.fleet.reset()
        self._modulating = bool(np.count_nonzero(self.fleet.modulating))  # a fleet's stations are what they are
        if self.reference is not None:
            self.curve = ReferenceCurve(self.calendar.epoch_s, self.step_min * 60.0)
        beliefs = None
        if self.drivers is not None:
            d = self.config.drivers
            beliefs = DepartureBeliefs(self.drivers, d.quantile, self.calendar, self.fleet.n, d.priority_quantile)
        self.control = Controller(self.config, self.case, self.fleet.n, self.curve, beliefs)
        self.view = self.control.view
        self.records = RunRecorder(self.case, self.steps_per_day, self.step_min, self.records.on_day_end,
                                   self.records.limited)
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
        if self._ended_day:
            info["day_summary"] = self.records.close_day()
            self._begin_day(self.records.day + 1)
        self._advance()
        self._decision = self.control.decide(self.fleet.now)
        return self._decision, total, info

    def redecide(self) -> Decision:
        """The pending decision made again, on what the controller holds now (a reference changed since)."""
        self._decision = self.control.decide(self.fleet.now)
        return self._decision

    # -- internals ------------------------------------------------------------------------

    def _advance(self) -> None:
        """Apply the departures and arrivals due now and refresh the observation."""
        departed, _ = self.fleet.advance_events()
        self.records.departed(departed.count, departed.misses, departed.shortfall_kwh)
        self.view.apply(self.fleet.report(), at_min=self.fleet.now)

    def _charge_step(self, commands: Commands, d: Decision, action: int) -> float:
        k = self._k
        fleet = self.fleet
        plugged = fleet.plugged
        # On/off stations charge at their max whatever the limit; only modulating ones read it.
        fleet_kw = fleet.charge(commands.on, commands.power_kw) if self._modulating else fleet.charge(commands.on)
        charging = fleet.power_kw > 0.0
        signal = self._pv_today[k] if self.case is Case.pv else self._ref_today[k]
        r = step_reward(self.case, fleet_kw, signal)
        self.records.record_step(k, fleet_kw=fleet_kw, signal_kw=signal, reward=r, n_min=d.n_min, n_max=d.n_max,
                                 action=action, forced=int(np.count_nonzero(charging & commands.forced)),
                                 n_plugged=int(np.count_nonzero(plugged)),
                                 n_charging=int(np.count_nonzero(charging)), capped=commands.n_capped)
        if self.case is Case.pv:
            self.control.observe_pv(signal)  # the sample of this step is seen from the next on
        self.fleet.tick()
        self._k += 1
        self._ended_day = self._k == self._steps_today
        if self._ended_day:
            self._k = 0
        return r

    def _begin_day(self, day: int) -> None:
        self._k = 0
        self._ended_day = False
        self._steps_today = self.calendar.steps_in_day(day)  # 24 h, or 23 / 25 across a DST switch
        weather = forecast = None
        if self._pv_source is not None:
            pv_day = self._pv_source.day(day)
            self._pv_today = self.calendar.fit_day(pv_day.kw, day)
            weather, forecast = pv_day.weather_class, pv_day.forecast_class
        if self.curve is not None:
            # The simulator side hands out the purchased curve a day or two ahead, as a feed would.
            self.curve.put(*(simulated_reference(self.config, self.case, day, REFERENCE_DAYS_AHEAD + 1,
                                                 self.expected_daily_kwh) if self.signals is None
                             else self.signals.reference(day, REFERENCE_DAYS_AHEAD + 1)))
            self.curve.forget_before(self.calendar.day_start_step(max(0, day - 1)))
            start = self.calendar.day_start_step(day)
            self._ref_today = self.curve.steps(start, self._steps_today)
        self.records.begin_day(day, weather, forecast, self._steps_today)
        self.control.begin_day(day, forecast)


def control_steps(config: Config, days: int) -> int:
    """Control steps in the first `days` local days from the epoch (72 a day, except across a DST switch)."""
    return config.time.calendar().day_start_step(days) // config.time.steps_per_control


def simulate(config: Config, policy: Policy, days: int, case: Case | None = None,
             on_day_end: Callable[[DaySummary], None] | None = None,
             fleet: Fleet | SessionFleet | None = None, drivers: StayPredictor | None = None) -> SimResult:
    """Run `days` whole days of `case` under `policy`; the per-step trace and per-day summaries. `fleet` (default
    `make_fleet(config)`) is left as the run left it (a sessions replay's deliveries, say); `drivers` as FleetSim's."""
    if days < 1:
        raise ValueError("days must be at least 1")
    sim = FleetSim(config, case, fleet, drivers)
    policy.reset(config, sim.case)
    decision = sim.reset()
    sim.on_day_end = on_day_end
    for _ in range(control_steps(config, days)):
        decision, _, _ = sim.step(policy.act(decision))
    return sim.records.result(policy.name, sim.expected_daily_kwh)

