"""The aggregator's loop without the bus: messages in, commands and telemetry out.

It drives `common.control.controller.Controller` with FleetSim's call order, tick by tick (lockstep, `on_tick`):

    tick k:  statuses(k) → close step k−1 (fleet power from the statuses' `power_kw`, reward with
             the reference or the PV sample of k−1, PV sample k−1 observed) → close the day /
             begin the next (forecast from the PV sample of k) → departures of tick k counted →
             decide (control step) or admit arrivals → commands.

So `evfleet up --speed 0` and `evfleet simulate` produce the same trajectory. Live (`control_live`,
`admit_live`) makes the same Controller calls at wall-clock instants, on the latest status of every EV.

The EVs are learned from their statuses (`services.aggregator.intake`: a slot per EV id, the three status
formats held until the step applies them); the purchased curve is what the aggregator was given
(`ReferenceSchedule` messages, a file): it never reads the fleet's model. A silent PV feed is held, then
taken as 0 kW (`services.aggregator.pv_hold`); the commands go out per EV or per gateway's columns
(`services.aggregator.charge_commands`). Departures, deadline misses, early leaves and overstays are measured
from the statuses (`services.aggregator.stays`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from common.control.beliefs import DepartureBeliefs, StayPredictor
from common.control.controller import Commands, Controller
from common.control.dispatch import band_kw
from common.control.observation import FleetView
from common.control.policy import Decision, Policy
from common.control.reference import ReferenceCurve
from common.learn.experience import Observed
from common.model.config import Case, Config
from common.model.rewards import reward
from common.model.station_report import Report
from common.sim.records import DaySummary, RunRecorder, SimResult
from common.wire.columns import EVStatusColumns
from common.wire.guard import Rejections
from common.wire.messages import MAX_ENTRIES, EVStatus, PVSample, ReferenceSchedule, Telemetry, Tick
from common.wire.rows import StatusRows
from services.aggregator.charge_commands import Command, command_messages
from services.aggregator.intake import StatusIntake
from services.aggregator.pv_hold import PV_HOLD_MIN, held_pv_kw
from services.aggregator.stays import Stays
from services.clock import SimClock

LIVE_DEFAULT_CLASS = 2  # PV case without any forecast: the middle weather class (our choice)


@dataclass
class StepOutput:
    """What one tick makes the aggregator say."""

    commands: list[tuple[str | None, Command]] = field(default_factory=list)  # (gateway or None, cmd)
    columns: list[dict] = field(default_factory=list)  # ChargeCommandColumns field maps, one per columnar gateway

    telemetry: Telemetry | None = None
    day_summary: DaySummary | None = None

    @property
    def n_commands(self) -> int:
        return len(self.commands) + sum(len(c["ev_id"]) for c in self.columns)


@dataclass
class Transition:
    """One control step of experience for `--learn`: what the learner keeps of s and s' (`Observed`:
    features, H and r̂ over H), the action and the reward summed over the step."""

    day: int
    step: int  # control-step index within the day (0 … controls per day − 1): with `day`, the store's key
    state: Observed
    action: int
    reward: float
    next_state: Observed


class SiteObserver(Protocol):
    """What the site's history is told of the inputs as they are applied (`services.aggregator.history`)."""

    def statuses(self, core: AggregatorCore, idx: np.ndarray, was_plugged: np.ndarray, at_min: np.ndarray,
                 needed: np.ndarray) -> None: ...

    def pv(self, core: AggregatorCore, msg: PVSample) -> None: ...


class AggregatorCore:
    """Fleet view from statuses, state, policy, dispatch and the run's records."""

    def __init__(self, config: Config, case: Case, policy: Policy, expected_daily_kwh: float | None = None,
                 n_slots: int | None = None, drivers: StayPredictor | None = None) -> None:
        """`expected_daily_kwh` only labels the run's summary (sim mode: the simulated fleet's `E`, handed in by
        the simulator's side); control follows the purchased curve received (`on_reference`). `drivers`: a driver
        model dispatch plans departures with (docs/design.md §9.7), as in process."""
        self.config, self.case, self.policy = config, Case(case), policy
        policy.reset(config, self.case)
        self.expected_daily_kwh = expected_daily_kwh
        n = n_slots if n_slots is not None else min(config.fleet.n_evs, 1024)  # grows as EVs appear
        t = config.time
        self.calendar = t.calendar()
        self.step_min, self.spc, self.spd = t.sim_step_min, t.steps_per_control, t.steps_per_day
        self.reference = None if self.case is Case.pv else ReferenceCurve(self.calendar.epoch_s, self.step_min * 60.0)
        self.price: ReferenceCurve | None = None  # the energy price a feed sent (currency/kWh), if any
        self.control = Controller(config, self.case, n, self.reference)
        self.use_drivers(drivers)
        self.stays = Stays(config, n)
        self.dt_h = self.step_min / 60.0
        self.validity_min = t.control_step_min + self.step_min / 2  # a little more than a control step
        self.clock = SimClock(config)
        self.power = np.zeros(n)  # each slot's latest reported power (kW)
        self.intake = StatusIntake(n, self._grow)  # slots per EV id, statuses held until the step applies them
        self.pv: dict[int, PVSample] = {}
        self.rejected = Rejections()  # shared with the service's Inbox: one count for telemetry
        self.flags: dict[str, str] = {}  # degraded conditions in force, into every telemetry message
        self.limit_kw = config.site.max_kw
        self.records = RunRecorder(self.case, self.spd, self.step_min, limited=self.limit_kw is not None)
        self._flex = (0.0, 0.0)  # the decision in force's band in kW: the power at n_min and at n_max
        self.decision: Decision | None = None
        self.commands: Commands | None = None
        self.action = 0
        self._row: dict[str, int] = {}
        self._live_pv: PVSample | None = None  # live: the latest PV sample
        self._seq = 0
        self._day = -1
        self._reward_acc = 0.0
        self._prev: tuple[int, int, Observed, int] | None = None  # (day, control index, s, action)
        self._last_k: int | None = None  # the last tick seen (None: none yet, a core that may join mid-run)
        self.pv_hold_min = PV_HOLD_MIN
        self._pv_last: tuple[int, PVSample] | None = None
        self._ended = [0, 0, 0.0]  # stays ended in the statuses applied, not yet in the day's records
        self._live_until: float | None = None  # live: when the commands of the last decision expire
        self.on_transition: Callable[[Transition], None] | None = None
        # What the learner keeps of a decision, taken when it is made (the view behind it moves on).
        self.observe: Callable[[Decision], Observed] | None = None
        self.history: SiteObserver | None = None  # the site's history (services.aggregator.history): stays, PV
        self.learning: dict[str, str] = {}  # the learning loop's state, into every telemetry (docs/services.md)

    @property
    def view(self) -> FleetView:
        return self.control.view

    def use_drivers(self, drivers: StayPredictor | None) -> None:
        """Plan departures with another driver model from the next decision on (None: the declared ones): a
        model promoted while the site runs brings its own (`services.aggregator.autonomy`)."""
        beliefs = None
        if drivers is not None:
            d = self.config.drivers
            beliefs = DepartureBeliefs(drivers, d.quantile, self.calendar, self.view.n, d.priority_quantile)
        self.control.set_beliefs(beliefs)

    # -- inputs -----------------------------------------------------------------------------------------------

    def on_status(self, msg: EVStatus, gateway: str | None = None) -> None:
        self.intake.on_status(msg, gateway)

    def on_status_rows(self, rows: StatusRows) -> None:
        self.intake.on_status_rows(rows)

    def on_status_columns(self, msg: EVStatusColumns) -> None:
        self.intake.on_status_columns(msg)

    def drop_sources(self, source_ids: set[str] | frozenset[str]) -> int:
        """Stations or gateways that are gone (presence): their EVs count as unplugged until they report again.

        Returns how many plugged EVs this made unavailable. Statuses of theirs still pending are dropped
        too (they were sent before the station died).
        """
        if not source_ids:
            return 0
        slots = self.intake.drop_sources(source_ids)
        if slots.size == 0:
            return 0
        n = int(np.count_nonzero(self.view.plugged[slots]))
        self.view.plugged[slots] = False
        self.power[slots] = 0.0
        return n

    def on_pv(self, msg: PVSample) -> None:
        self.pv[self.clock.step_of(msg.time)] = msg
        if self.history is not None:
            self.history.pv(self, msg)

    def on_reference(self, msg: ReferenceSchedule) -> None:
        """A purchased schedule (tracking cases): it replaces the curve where it covers it."""
        if self.reference is not None:
            self.reference.put(msg.start, msg.step_s, msg.values_kw)
        if msg.flag is not None:  # the feed's own degraded condition (docs/openadr.md), until it says otherwise
            self.flags["reference_feed"] = msg.flag
        else:
            self.flags.pop("reference_feed", None)
        if msg.price is not None:  # carried for the controllers that use it (none does yet): kept on the same grid
            if self.price is None:
                self.price = ReferenceCurve(self.calendar.epoch_s, self.step_min * 60.0)
            self.price.put(msg.start, msg.step_s, [np.nan if p is None else p for p in msg.price])

    def reference_missing(self, k: int, n: int) -> bool:
        """Whether the curve lacks any of steps k … k+n−1 (always False in the PV case)."""
        return self.reference is not None and not self.reference.covers(k, n)

    # -- statuses into the view -------------------------------------------------------------------------------

    def _grow(self, n: int) -> None:
        m = self.view.n
        self.control.view = self.view.grown(n)
        self.stays.grow(n)
        self.power = np.concatenate([self.power, np.zeros(n - m)])
        if self.commands is not None:
            for name in ("on", "forced", "commanded", "power_kw", "capped"):
                old = getattr(self.commands, name)
                if old is not None:
                    setattr(self.commands, name, np.concatenate([old, np.zeros(n - m, dtype=old.dtype)]))

    def _apply_pending(self, keep_power: bool = False) -> None:
        if not keep_power:  # lockstep: an EV that does not report this step draws nothing
            self.power[:] = 0.0
        self.intake.apply(self.view.tie_rank, self._take)

    def _take(self, idx: np.ndarray, time_s: np.ndarray, plugged: np.ndarray, departure_s: np.ndarray,
              needed: np.ndarray, to_full: np.ndarray, power: np.ndarray, max_kw: np.ndarray, min_kw: np.ndarray,
              modulating: np.ndarray, soc: np.ndarray, station: list[str] | None = None,
              loop: tuple[np.ndarray, np.ndarray] | None = None, driver: list[str | None] | None = None) -> None:
        """Statuses of the slots `idx` into the view (NaN: null), stays measured, the site's fallbacks applied;
        `station`: their stations' ids; `loop`: the closed loop's (not_following, not_drawing), None where the
        sender has none; `driver`: their drivers' ids (None: none known; the view keeps a stay's from its
        plug-in)."""
        epoch = self.clock.epoch_s
        view = self.view
        was = view.plugged[idx] & view.known[idx]
        at_min = (time_s - epoch) / 60.0
        departure, to_full, ended = self.stays.observe(
            idx, view.tie_rank[idx], was, at_min, plugged, (departure_s - epoch) / 60.0, needed, to_full)
        self._ended[0] += ended.departures
        self._ended[1] += ended.deadline_misses
        self._ended[2] += ended.shortfall_kwh
        view.apply(Report(plugged=plugged, departure_min=departure, energy_needed_kwh=needed,
                          energy_to_full_kwh=to_full, max_power_kw=max_kw, soc=soc, min_power_kw=min_kw,
                          modulating=modulating, station_id=station, driver_id=driver, power_kw=power,
                          not_following=None if loop is None else loop[0],
                          not_drawing=None if loop is None else loop[1]), idx, at_min)
        self.power[idx] = power
        if self.history is not None:
            self.history.statuses(self, idx, was, at_min, needed)

    # -- lockstep: the tick -----------------------------------------------------------------------------------

    def needs_pv(self, tick: Tick) -> bool:
        """Lockstep: a PV-case tick waits for the PV sample of its step (the closing tick only when learning:
        the last transition's s' needs the next day's forecast). The service stops waiting when the
        feed is gone; the step then runs on `_pv_at`'s held value."""
        return (self.case is Case.pv and tick.step not in self.pv
                and (not tick.end or (self.on_transition is not None and self._prev is not None)))

    def on_tick(self, tick: Tick) -> StepOutput:
        """One lockstep step. A core that starts mid-run (a restarted aggregator) joins at any tick: it
        closes no step it did not see begin, starts the day's trace where it is, and commands from its
        first control step on (until then the stations keep their last commands, then the fail-safe)."""
        k = tick.step
        out = StepOutput()
        self._apply_pending()
        joined = self._last_k is not None and self._last_k == k - 1
        if not joined:  # ticks were missed (a router lost a while): the control step in progress was not lived
            self._prev = None  # whole, so it is no transition (its reward and s' would be wrong)
        self._last_k = k
        day, i = self.calendar.day_step(k)
        if k > 0 and joined and self.decision is not None:
            out.telemetry, out.day_summary = self._close_step(k - 1)
        if tick.end:
            if self.on_transition is not None and self._prev is not None and k % self.spc == 0:
                # The closing statuses are the state the last control step led to: its s'.
                if i == 0:
                    self._begin_day(day, k)
                self._finish_learning(self.control.decide(k * self.step_min))
            self._finish_learning(None)
            return out
        if i == 0 or day != self._day:
            self._begin_day(day, k)
        # Departures as the statuses show them (the tick's own figures are the simulator's, for comparison).
        self.records.departed(*self._take_ended())
        now = k * self.step_min
        if k % self.spc == 0:
            self._flag_reference(k)
            d = self.control.decide(now)
            self._finish_learning(d)
            self._act(d)
            if self.on_transition is not None and self.observe is not None:
                self._prev = (self._day, i // self.spc, self.observe(d), self.action)
            self._reward_acc = 0.0
            slots = np.flatnonzero(self.commands.commanded)
        elif self.commands is None:  # joined between two control steps: nothing decided yet
            slots = np.zeros(0, dtype=np.int64)
        else:
            slots = np.flatnonzero(self.control.admit_arrivals(self.commands, now))
        self._row = {"n_plugged": int(np.count_nonzero(self.view.plugged))}
        if slots.size:
            self._command(out, slots)
        for p in [s for s in self.pv if s < k - 1]:
            del self.pv[p]
        if self.reference is not None:
            self.reference.forget_before(k - self.spd)
        return out

    def _begin_day(self, day: int, k: int) -> None:
        self._day = day
        weather = forecast = None
        if self.case is Case.pv:
            sample = self._pv_at(k)
            weather, forecast = sample.observed_class, sample.weather_class
            if forecast is None:  # no feed, or one without forecasts: assume partly cloudy
                forecast = LIVE_DEFAULT_CLASS
        self.records.begin_day(day, weather, forecast, self.calendar.steps_in_day(day))
        self.control.begin_day(day, forecast)

    def _pv_at(self, k: int) -> PVSample:
        """The PV sample of step k; without one (feed gone) the last one, held (`pv_hold.held_pv_kw`)."""
        sample = self.pv.get(k)
        if sample is not None:
            self._pv_last = (k, sample)
            self.flags.pop("pv", None)
            return sample
        t = self.clock.step_epoch(k)
        if self._pv_last is None:
            kw = self._held_pv(None, 0.0)
            return PVSample(seq=0, time=t, feed_id="-", power_kw=kw, interval_s=self.step_min * 60.0)
        k0, last = self._pv_last
        kw = self._held_pv(last.power_kw, (k - k0) * self.step_min)
        return last.model_copy(update={"time": t, "power_kw": kw})

    def _close_step(self, k: int) -> tuple[Telemetry, DaySummary | None]:
        """Step k has been charged: its fleet power is in the statuses that just arrived."""
        assert self.records.trace is not None and self.decision is not None and self.commands is not None
        day, i = self.calendar.day_step(k)
        fleet_kw = float(self.power.sum())
        charging = self.power > 0
        signal = self._pv_at(k).power_kw if self.case is Case.pv else self.control.reference_at(k * self.step_min)
        r = float(reward(self.case, fleet_kw, signal))
        self._reward_acc += r
        d = self.decision
        forced = int(np.count_nonzero(charging & self.commands.forced))
        self.records.record_step(i, fleet_kw=fleet_kw, signal_kw=signal, reward=r, n_min=d.n_min, n_max=d.n_max,
                                 action=self.action, forced=forced, n_plugged=self._row["n_plugged"],
                                 n_charging=int(np.count_nonzero(charging)), capped=self.commands.n_capped)
        if self.case is Case.pv:
            self.control.observe_pv(signal)  # the sample of step k is seen from step k+1 on
        tel = self._telemetry(self.clock.step_epoch(k), k, fleet_kw, signal, r, forced, self._row["n_plugged"],
                              int(np.count_nonzero(charging)))
        summary = self.records.close_day() if i == self.calendar.steps_in_day(day) - 1 else None
        return tel, summary

    def _take_ended(self) -> tuple[int, int, float]:
        count, misses, shortfall = self._ended
        self._ended = [0, 0, 0.0]
        return int(count), int(misses), float(shortfall)

    def _finish_learning(self, nxt: Decision | None) -> None:
        """Emit the transition of the control step that just ended (s' = the new decision's state)."""
        if self._prev is None or self.on_transition is None:
            return
        if nxt is None:  # the run ends: no successor state is known, so the step is not recorded
            self._prev = None
            return
        day, i, s, a = self._prev
        self._prev = None
        assert self.observe is not None
        self.on_transition(Transition(day, i, s, a, self._reward_acc, self.observe(nxt)))

    def result(self) -> SimResult:
        """The run's records (the days this core saw, so a partial first day after a restart)."""
        return self.records.result(self.policy.name, self.expected_daily_kwh)

    # -- live: wall clock, no tick ----------------------------------------------------------------------------

    def on_pv_live(self, msg: PVSample) -> None:
        """Live: a PV sample is history as soon as it arrives (feeds publish an interval once it has ended)."""
        self.control.observe_pv(msg.power_kw)
        self._live_pv = msg
        if self.history is not None:
            self.history.pv(self, msg)

    def _live_day(self, now_min: int) -> None:
        """Live: the local day and its forecast class, and the plant the PV features assume."""
        day = self.calendar.day_of_min(now_min)
        pv = self._live_pv
        forecast = pv.weather_class if pv is not None else None
        if self.case is Case.pv and forecast is None:
            forecast = LIVE_DEFAULT_CLASS  # no forecast yet (no feed, or one without it): assume partly cloudy
        if self.case is Case.pv:
            # The site's plant: the configured size, else per EV of those the stations report, never the
            # simulated fleet's size.
            pv_cfg = self.config.pv
            kwp = pv_cfg.plant_kwp if pv_cfg.plant_kwp is not None else pv_cfg.kwp_per_ev * len(self.intake.ids)
            if kwp != self.control.plant_kwp:
                self.control.plant_kwp = kwp
                self.control._clear_sky = None
        if day != self._day or forecast != self.control.forecast_class:
            self._day = day
            self.control.begin_day(day, forecast)

    def control_live(self, now_s: float, validity_s: float) -> StepOutput:
        """Live: one control step at wall time `now_s` on the latest status of every EV.

        The same Controller calls as a lockstep control step (decide → act → command every plugged
        EV); the telemetry's figures are those of the instant (latest reported power, the reference
        or the latest PV sample), and commands are valid for `validity_s` seconds.
        """
        self._apply_pending(keep_power=True)
        now_min = int(self.clock.minutes(now_s) // 1)
        self._live_day(now_min)
        k = now_min // self.step_min
        self._flag_reference(k)
        d = self.control.decide(now_min)
        self._act(d)
        assert self.commands is not None
        self._live_until = now_s + validity_s
        out = StepOutput()
        self._command(out, np.flatnonzero(self.commands.commanded), now_s, self._live_until)
        fleet_kw = float(self.power.sum())
        charging = self.power > 0
        signal = self._live_pv_kw(now_s) if self.case is Case.pv else self.control.reference_at(now_min)
        out.telemetry = self._telemetry(now_s, max(0, k), fleet_kw, signal,
                                        float(reward(self.case, fleet_kw, signal)),
                                        int(np.count_nonzero(charging & self.commands.forced)),
                                        int(np.count_nonzero(self.view.plugged)), int(np.count_nonzero(charging)))
        if self.reference is not None:
            self.reference.forget_before(k - self.spd)
        return out

    def admit_live(self, now_s: float, validity_s: float) -> StepOutput:
        """Live, between decisions: an EV that has just plugged in gets its command at once — idle until the
        next decision, or at full power when it is already critical — never the stations' fail-safe."""
        self._apply_pending(keep_power=True)
        out = StepOutput()
        if self.commands is None:
            self.commands = self.control.no_commands()
        new = self.view.plugged & ~self.commands.commanded
        if not new.any():
            return out
        now_min = int(self.clock.minutes(now_s) // 1)
        self._live_day(now_min)
        slots = np.flatnonzero(self.control.admit_arrivals(self.commands, now_min))
        until = self._live_until if self._live_until is not None and self._live_until > now_s else now_s + validity_s
        self._command(out, slots, now_s, until)
        return out

    def _live_pv_kw(self, now_s: float) -> float:
        """Live: the latest PV sample's power, held while its feed is silent (`pv_hold.held_pv_kw`)."""
        pv = self._live_pv
        # A sample is due one interval after its end.
        silent_min = 0.0 if pv is None else (now_s - (pv.time + 2 * pv.interval_s)) / 60.0
        return self._held_pv(None if pv is None else pv.power_kw, silent_min)

    # -- what both loops say: decisions, commands, telemetry, flags -------------------------------------------

    def _act(self, d: Decision) -> None:
        """The policy's action on decision `d`, and the commands it makes."""
        self.decision = d
        self.action = int(self.policy.act(d))
        self.commands = self.control.command(d, self.action)
        self._flex = band_kw(d.sets, self.view)

    def _command(self, out: StepOutput, slots: np.ndarray, now_s: float | None = None,
                 until: float | None = None) -> None:
        """The commands of `slots` into `out`; by default at the decision's time, valid a little over a control step."""
        assert self.commands is not None
        if until is None or now_s is None:
            assert self.decision is not None
        if until is None:
            until = self.clock.epoch(self.decision.now_min + self.validity_min)
        now = self.clock.epoch(self.decision.now_min) if now_s is None else now_s
        out.commands, out.columns, self._seq = command_messages(self.commands, slots, self.intake, now, until,
                                                                self._seq)

    def _telemetry(self, time_s: float, step: int, fleet_kw: float, signal: float, r: float, forced: int,
                   n_plugged: int, n_charging: int) -> Telemetry:
        d = self.decision
        assert d is not None
        t = self.stays.total
        self._seq += 1
        limit = self.limit_kw
        return Telemetry(
            seq=self._seq, time=time_s, step=step, day=max(0, self._day),
            state=dict(zip(d.features, d.state.tolist(), strict=True)), action=self.action, n_min=d.n_min,
            n_max=d.n_max, fleet_kw=fleet_kw, reference_kw=None if self.case is Case.pv else signal,
            pv_kw=signal if self.case is Case.pv else None, reward=r, forced=forced, n_plugged=n_plugged,
            n_charging=n_charging, policy=self.policy.name, rejected=self.rejected.snapshot(), flags=dict(self.flags),
            departures=t.departures, deadline_misses=t.deadline_misses, shortfall_kwh=t.shortfall_kwh,
            left_early=t.left_early, left_early_kwh=t.left_early_kwh, overstays=t.overstays,
            fallbacks=self.stays.fallbacks(self.view.plugged),
            capped=self.commands.n_capped if self.commands is not None else 0, max_kw=limit,
            headroom_kw=None if limit is None else limit - fleet_kw, band_min_kw=self._flex[0],
            band_max_kw=self._flex[1], not_following=self._flagged(self.view.not_following),
            not_drawing=self._flagged(self.view.not_drawing), fixed_kw=d.sets.fixed_kw, learning=dict(self.learning),
        )

    def _flagged(self, flag: np.ndarray) -> list[str]:
        """The stations of the plugged EVs the closed loop flags now, sorted (telemetry's first MAX_ENTRIES)."""
        slots = np.flatnonzero(flag & self.view.plugged)
        if not slots.size:
            return []
        ids, station_of = self.intake.ids, self.intake.station_of
        return sorted({station_of.get(s, ids[s]) for s in slots.tolist()})[:MAX_ENTRIES]

    def _flag_reference(self, k: int) -> None:
        """Telemetry says when the control step runs without a purchased curve (it then follows 0 kW)."""
        if self.reference is None:
            return
        if self.reference.covers(k, self.spc):
            self.flags.pop("reference", None)
        else:
            until = self.reference.known_until(k)
            self.flags["reference"] = ("no purchased curve for this control step: following 0 kW" if until == k else
                                       "the purchased curve ends within this control step: 0 kW after it")

    def _held_pv(self, last_kw: float | None, silent_min: float) -> float:
        kw, flag = held_pv_kw(last_kw, silent_min, self.pv_hold_min)
        if flag is None:
            self.flags.pop("pv", None)
        else:
            self.flags["pv"] = flag
        return kw
