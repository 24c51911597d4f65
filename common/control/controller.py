"""The aggregator's side of the control loop, shared by the simulator and the aggregator service.

It holds only what the aggregator can know — the stations' latest reports (`FleetView`), the PV
samples seen so far, the day's forecast class and the purchased curve it was given
(`ReferenceCurve`) — and turns a policy's action into per-EV commands with their kW limits.
`FleetSim` drives it from the simulated fleet; the aggregator service drives it from bus messages:
the same calls, so the same trajectory. Time of day and day boundaries are the site's local ones
(`common.model.config.Calendar`, docs/design.md §2).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np

from common.control.beliefs import DRIVER_FEATURES, DepartureBeliefs
from common.control.dispatch import commanded_kw, dispatch
from common.control.observation import FleetView
from common.control.policy import Decision
from common.control.reference import ReferenceCurve
from common.control.state import (
    DUE_WINDOWS_MIN,
    PVHistory,
    all_feature_names,
    block_steps,
    due_kwh_within,
    fill_under,
    fleet_ahead,
    fleet_sets,
    pv_ahead,
    state_values,
    tracking_ahead,
)
from common.model.config import Case, Config


@dataclass
class Commands:
    """What the EVs are told for one control step, over view slots."""

    on: np.ndarray  # charges (at `power_kw`)
    forced: np.ndarray  # charging because critical (U, or critical on arrival)
    commanded: np.ndarray  # has a command this control step (charge or idle)
    power_kw: np.ndarray  # the kW limit commanded: max power, a modulating marginal EV's share, or 0
    capped: np.ndarray | None = None  # critical EVs the site's power limit keeps idle (None: no limit)

    @property
    def n_capped(self) -> int:
        return 0 if self.capped is None else int(np.count_nonzero(self.capped))


class Controller:
    """State building, dispatch and the mid-step arrival rule, from observations only."""

    def __init__(self, config: Config, case: Case, n_slots: int, reference: ReferenceCurve | None = None,
                 beliefs: DepartureBeliefs | None = None) -> None:
        """`reference` is the purchased curve as received (tracking cases; it fills in as schedules come,
        and a step it does not know is followed at 0 kW). `beliefs`: a driver model's departures to plan
        with (docs/design.md §9.7); None: the declared ones. With it the state carries `DRIVER_FEATURES` too."""
        self.config, self.case = config, case
        self.beliefs = beliefs
        self.features = all_feature_names(case) + (DRIVER_FEATURES if beliefs is not None else ())
        self.step_min = config.time.sim_step_min
        self.spc = config.time.steps_per_control
        self.spd = config.time.steps_per_day
        self.calendar = config.time.calendar()
        self.view = FleetView(n_slots)
        self.pv = PVHistory(config)
        self.reference = None
        if case is not Case.pv:
            self.reference = reference or ReferenceCurve(self.calendar.epoch_s, self.step_min * 60.0)
        self.plant_kwp: float | None = None  # the PV plant the features assume; None: the configuration's
        self.day = 0
        self.forecast_class: int | None = None
        self.step_h = self.step_min / 60.0
        self._clear_sky: tuple[int, np.ndarray] | None = None  # (day, the plant's clear-sky kW per step)

    def set_beliefs(self, beliefs: DepartureBeliefs | None) -> None:
        """Plan with another driver model's departures from the next decision on (None: the declared ones); the
        state carries `DRIVER_FEATURES` exactly while there is one. The new beliefs predict every plugged stay at
        the next decision, from what was known at its plug-in."""
        if beliefs is not None:
            beliefs.grow(self.view.n)
        self.beliefs = beliefs
        self.features = all_feature_names(self.case) + (DRIVER_FEATURES if beliefs is not None else ())

    def begin_day(self, day: int, forecast_class: int | None = None) -> None:
        self.day, self.forecast_class = day, forecast_class

    def clear_sky_kw(self) -> np.ndarray:
        """The plant's clear-sky output over today's steps (the aggregator knows its plant and the sun)."""
        if self._clear_sky is None or self._clear_sky[0] != self.day:
            from common.model.pv import clear_sky_kw

            kw = clear_sky_kw(self.config, self.day)
            if self.plant_kwp is not None:  # a live site's plant, not one sized to the simulated fleet
                configured = self.config.pv.plant_size_kwp(self.config.fleet.n_evs)
                kw = kw * (self.plant_kwp / configured) if configured > 0 else kw * 0.0
            self._clear_sky = (self.day, self.calendar.fit_day(kw, self.day))
        return self._clear_sky[1]

    def observe_pv(self, kw: float) -> None:
        """A PV sample (the mean of the step that just ended)."""
        self.pv.push(kw)

    def reference_steps(self, k: int, n: int) -> np.ndarray:
        """The purchased kW of absolute steps k … k+n−1; 0 where no schedule covers a step (flagged by the caller).
        Read-only."""
        assert self.reference is not None
        return self.reference.followed(k, n)

    def reference_at(self, now_min: int) -> float:
        return float(self.reference_steps(now_min // self.step_min, 1)[0])

    def _sets(self, now_min: int):
        """V, U and the times at `now_min`. A driver still plugged past the declared departure is served as
        due now: the departure is taken as the end of this control step, so the EV is critical while it
        needs energy and is expected to draw until the next decision (docs/design.md §9.2)."""
        v = self.view
        rank = None
        if self.beliefs is not None:  # plan with the departure the site believes, never later than declared
            self.beliefs.refresh(v)
            idx, planned = self.beliefs.planned(v, now_min)
            v.departure_min[idx] = planned
            if self.beliefs.priority_quantile is not None:  # and rank by another quantile of the same belief
                idx, ranked = self.beliefs.planned(v, now_min, self.beliefs.priority_quantile)
                rank = v.departure_min.copy()
                rank[idx] = ranked
        late = v.plugged & v.known & (v.departure_min <= now_min)
        if late.any():
            v.departure_min[late] = now_min + self.config.time.control_step_min
            if rank is not None:
                rank[late] = np.minimum(rank[late], v.departure_min[late])
        return fleet_sets(v, now_min, self.config, rank)

    def decide(self, now_min: int) -> Decision:
        """The decision context at a control step: state, feasible bounds, signal ahead."""
        sets = self._sets(now_min)
        k = now_min // self.step_min
        day, i = self.calendar.day_step(k)
        wall = self.calendar.minute_of_day(now_min)  # t: the site's wall clock (§2), not a fixed offset
        rest = self.calendar.steps_in_day(day) - i  # steps until local midnight
        if self.case is Case.pv:
            values = state_values(self.view, sets, self.config, self.case, self.pv, self.forecast_class, wall)
            signal = np.full(self.spc, self.pv.latest_kw())
            clear = self.clear_sky_kw()[i:]
            ahead = clear * self.config.pv.class_clear_sky_index[int(self.forecast_class) - 1]
            values += pv_ahead(self.pv.latest_kw(), clear, self.step_h,
                               self.config.pv.class_clear_sky_index[int(self.forecast_class) - 1])
            due = due_kwh_within(self.view, sets, self.step_min, DUE_WINDOWS_MIN)
        else:
            values = state_values(self.view, sets, self.config, self.case, minute_of_day=wall)
            signal = self.reference_steps(k, self.spc)
            ahead = self.reference_steps(k, self.spd)  # 24 h of the purchased curve from now
            today = self.reference_steps(k, rest)
            # The block's due energy and the fleet's 1, 2 and 4 h ones in one pass.
            end = block_steps(today)
            block, *due = due_kwh_within(self.view, sets, self.step_min, (end * self.step_min, *DUE_WINDOWS_MIN))
            values += tracking_ahead(today, self.step_h, block, end)
        values += fleet_ahead(self.view, sets, self.step_min, due)
        if self.beliefs is not None:
            values += self.beliefs.features(self.view, now_min)
        state = np.array(values, dtype=np.float64)
        # What a modulating marginal EV fills up to: the signal over the control step (dispatch, §3.4); the
        # mean as np.mean takes it.
        self.view.target_kw = float(np.add.reduce(signal)) / signal.size
        arrivals = None if self.beliefs is None else partial(self.beliefs.arrivals_ahead, now_min, rest, self.step_min)
        return Decision(self.case, self.day, now_min, state, self.features, sets, self.view, signal, self.step_min,
                        ahead, rest, arrivals)

    def command(self, decision: Decision, action: int) -> Commands:
        """Dispatch `action` (the least-laxity EVs, U first); every plugged EV gets a command with its kW limit."""
        sets = decision.sets
        on = dispatch(sets, self.view, int(action))
        power = commanded_kw(sets, self.view, int(action), self.view.target_kw)
        # Forced: charging because critical. Without a limit U is inside every action, so this is U itself.
        return Commands(on=on, forced=sets.critical & on, commanded=self.view.plugged.copy(), power_kw=power,
                        capped=None if sets.capped is None else sets.capped.copy())

    def no_commands(self) -> Commands:
        """Commands before any decision: nobody commanded yet (arrivals are admitted into them)."""
        n = self.view.n
        limited = self.config.site.max_kw is not None
        return Commands(on=np.zeros(n, dtype=bool), forced=np.zeros(n, dtype=bool),
                        commanded=np.zeros(n, dtype=bool), power_kw=np.zeros(n),
                        capped=np.zeros(n, dtype=bool) if limited else None)

    def admit_arrivals(self, commands: Commands, now_min: int) -> np.ndarray:
        """EVs plugged in since the decision: idle until the next one, unless critical already (then at max power).

        Updates `commands` in place; returns the mask of newly commanded EVs.
        """
        new = self.view.plugged & ~commands.commanded
        if np.count_nonzero(new):
            sets = self._sets(now_min)
            late = new & sets.critical
            limit = self.config.site.max_kw
            if limit is not None and late.any():
                # Late critical arrivals charge only within what the site limit leaves, least laxity first.
                idx = np.flatnonzero(late)
                idx = idx[np.lexsort((self.view.tie_rank[idx], sets.laxity_min[idx]))]
                headroom = limit - sets.fixed_kw - float(commands.power_kw[commands.on].sum())
                fits = fill_under(self.view.max_power_kw[idx], headroom)
                late = np.zeros(self.view.n, dtype=bool)
                late[idx[fits]] = True
                if commands.capped is None:
                    commands.capped = np.zeros(self.view.n, dtype=bool)
                commands.capped[idx[~fits]] = True
            commands.on |= late
            commands.forced |= late
            commands.commanded |= new
            commands.power_kw[late] = self.view.max_power_kw[late]
        return new
