"""The signals a site really had, for replaying its days (docs/design.md §9.8).

A site's gate (`common.yardstick.gate`) replays its recorded days as sessions; the purchased curve and the PV
of those days are not what a model of the site would give today (a day-ahead curve rebuilt from the history,
the weather chain): they are what the site had, recorded step by step (`services.aggregator.history`). The
simulator takes them in place of its own (`FleetSim(signals=...)`): the controller is handed the recorded
curve a day ahead, as the feed handed it, and the rewards are counted against it and the recorded PV.

A step the site had no curve for is 0 kW (the live controller followed 0 kW there, flagged); a step without
a PV sample is 0 kW; a day without a forecast takes the partly cloudy class, as the live aggregator does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from common.model.config import Config

if TYPE_CHECKING:  # pvlib takes seconds to import: only a PV replay pays for it
    from common.model.pv import PVDay

DEFAULT_CLASS = 2  # no forecast recorded: partly cloudy (the live aggregator's assumption)


@dataclass(frozen=True)
class RecordedSignals:
    """Per simulation step from a replay's epoch: the purchased curve and the PV the site had (NaN: none)."""

    config: Config  # the replay's (its calendar puts the steps on local days)
    reference_kw: np.ndarray
    pv_kw: np.ndarray
    forecast_class: np.ndarray  # per local day, 0 where none was recorded
    weather_class: np.ndarray  # per local day, 0 where none was recorded

    @classmethod
    def from_rows(cls, config: Config, rows: dict[float, dict], days: int) -> RecordedSignals:
        """From recorded rows keyed by their step's start (epoch s), over `days` local days from the epoch."""
        cal = config.time.calendar()
        step_s = config.time.sim_step_min * 60.0
        n = cal.day_start_step(days)
        ref, pv = np.full(n, np.nan), np.full(n, np.nan)
        fc, wc = np.zeros(days, dtype=np.int64), np.zeros(days, dtype=np.int64)
        for t, row in rows.items():
            k = round((t - cal.epoch_s) / step_s)
            if not 0 <= k < n:
                continue
            if row.get("reference_kw") is not None:
                ref[k] = row["reference_kw"]
            if row.get("pv_kw") is not None:
                pv[k] = row["pv_kw"]
            d = cal.day_step(k)[0]
            if row.get("forecast_class") and not fc[d]:
                fc[d] = int(row["forecast_class"])
            if row.get("weather_class") and not wc[d]:
                wc[d] = int(row["weather_class"])
        return cls(config, ref, pv, fc, wc)

    def _steps(self, values: np.ndarray, first: int, n: int) -> np.ndarray:
        out = np.zeros(n)
        lo, hi = max(0, first), min(values.size, first + n)
        if hi > lo:
            out[lo - first: hi - first] = np.nan_to_num(values[lo:hi], nan=0.0)
        return out

    def day(self, d: int) -> PVDay:
        """Day `d`'s PV as a `PVSource` gives it: 24 hours of steps in absolute time from the day's start."""
        from common.model.pv import PVDay

        cal = self.config.time.calendar()
        kw = self._steps(self.pv_kw, cal.day_start_step(d), self.config.time.steps_per_day)
        forecast = int(self.forecast_class[d]) if 0 <= d < self.forecast_class.size and self.forecast_class[d] else \
            DEFAULT_CLASS
        weather = int(self.weather_class[d]) if 0 <= d < self.weather_class.size and self.weather_class[d] else forecast
        kw.setflags(write=False)
        return PVDay(kw=kw, weather_class=weather, forecast_class=forecast)

    def reference(self, first_day: int, days: int) -> tuple[float, float, np.ndarray]:
        """The recorded curve over local days `first_day` … `first_day + days − 1` as one schedule (start epoch s,
        step s, kW per step), as `common.sim.simulator.simulated_reference` gives the simulated one."""
        cal = self.config.time.calendar()
        step_s = self.config.time.sim_step_min * 60.0
        first = cal.day_start_step(first_day)
        n = cal.day_start_step(first_day + days) - first
        return cal.epoch_s + first * step_s, step_s, self._steps(self.reference_kw, first, n)
