"""The aggregator's side of the control loop, shared by the simulator and the aggregator service.

It holds only what the aggregator can know — the stations' latest reports (`FleetView`), the PV
samples seen so far, the day's forecast class and the reference curve — and turns a policy's
action into per-EV commands. `FleetSim` drives it from the simulated fleet; the aggregator
service drives it from bus messages: the same calls, so the same trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.control.dispatch import dispatch
from common.control.observation import FleetView
from common.control.policy import Decision
from common.control.state import (
    PVHistory,
    all_feature_names,
    build_state,
    fleet_ahead,
    fleet_sets,
    pv_ahead,
    tracking_ahead,
)
from common.model.config import MINUTES_PER_DAY, Case, Config
from common.model.rewards import reference_kw


@dataclass
class Commands:
    """What the EVs are told for one control step, masks over view slots."""

    on: np.ndarray  # charge at full power
    forced: np.ndarray  # charging because critical (U, or critical on arrival)
    commanded: np.ndarray  # has a command this control step (charge or idle)


class Controller:
    """State building, dispatch and the mid-step arrival rule, from observations only."""

    def __init__(self, config: Config, case: Case, n_slots: int, expected_daily_kwh: float) -> None:
        self.config, self.case = config, case
        self.features = all_feature_names(case)
        self.step_min = config.time.sim_step_min
        self.spc = config.time.steps_per_control
        self.view = FleetView(n_slots)
        self.pv = PVHistory(config)
        self.reference = None if case is Case.pv else reference_kw(config, case, expected_daily_kwh)
        self.day = 0
        self.forecast_class: int | None = None
        self.step_h = self.step_min / 60.0
        self._clear_sky: tuple[int, np.ndarray] | None = None  # (day, the plant's clear-sky kW per step)

    def begin_day(self, day: int, forecast_class: int | None = None) -> None:
        self.day, self.forecast_class = day, forecast_class

    def clear_sky_kw(self) -> np.ndarray:
        """The plant's clear-sky output over today's steps (the aggregator knows its plant and the sun)."""
        if self._clear_sky is None or self._clear_sky[0] != self.day:
            from common.model.pv import clear_sky_kw

            self._clear_sky = (self.day, clear_sky_kw(self.config, self.day))
        return self._clear_sky[1]

    def observe_pv(self, kw: float) -> None:
        """A PV sample (the mean of the step that just ended)."""
        self.pv.push(kw)

    def reference_at(self, now_min: int) -> float:
        assert self.reference is not None
        return float(self.reference[(now_min % MINUTES_PER_DAY) // self.step_min])

    def decide(self, now_min: int) -> Decision:
        """The decision context at a control step: state, feasible bounds, signal ahead."""
        sets = fleet_sets(self.view, now_min, self.config)
        k = (now_min % MINUTES_PER_DAY) // self.step_min
        if self.case is Case.pv:
            paper = build_state(self.view, sets, self.config, self.case, self.pv, self.forecast_class)
            signal = np.full(self.spc, self.pv.latest_kw())
            clear = self.clear_sky_kw()[k:]
            ahead = clear * self.config.pv.class_clear_sky_index[int(self.forecast_class) - 1]
            extra = pv_ahead(self.pv.latest_kw(), clear, self.step_h)
        else:
            paper = build_state(self.view, sets, self.config, self.case)
            signal = self.reference[k : k + self.spc]
            # The purchased curve is the same every day: 24 h of it from now (today's part feeds the features).
            ahead = np.concatenate([self.reference[k:], self.reference[:k]])
            extra = tracking_ahead(self.reference[k:], self.step_h)
        state = np.concatenate([paper, extra, fleet_ahead(self.view, sets, self.step_min)])
        return Decision(self.case, self.day, now_min, state, self.features, sets, self.view, signal, self.step_min,
                        ahead)

    def command(self, decision: Decision, action: int) -> Commands:
        """Dispatch `action` (the least-laxity EVs, U first); every plugged EV gets a command."""
        on = dispatch(decision.sets, self.view, int(action))
        return Commands(on=on, forced=decision.sets.critical.copy(), commanded=self.view.plugged.copy())

    def admit_arrivals(self, commands: Commands, now_min: int) -> np.ndarray:
        """EVs plugged in since the decision: idle until the next one, unless critical already.

        Updates `commands` in place; returns the mask of newly commanded EVs.
        """
        new = self.view.plugged & ~commands.commanded
        if new.any():
            late = new & fleet_sets(self.view, now_min, self.config).critical
            commands.on |= late
            commands.forced |= late
            commands.commanded |= new
        return new
