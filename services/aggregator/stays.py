"""Stays as the aggregator measures them from station reports (docs/design.md §9.2, §9.4).

A live site has no simulator to say who left below target: the aggregator sees it in the statuses.
A stay begins with the first status showing the EV plugged, and ends with the first showing it
unplugged; that status's `energy_needed_kwh` is what the stay still lacked. The stay is then

- a **deadline miss** when it lacked energy and ended at or after the departure the controller
  planned with (declared, or the site's default stay) — the controller's miss;
- **left early** when it lacked energy and ended before that departure — the driver's choice;
- an **overstay** (counted once, while it lasts) when a status shows it still plugged past its
  declared departure; the controller serves such an EV as due now.

Where a station cannot tell, the site's fallbacks apply (`SiteConfig`): no declared departure means
the default stay from the stay's first status; an unknown energy to full means an empty battery
of the assumed size (at least the need), or exactly the need. In lockstep every figure equals the
simulator's own (its drivers leave exactly when they declared), so `evfleet up` writes the summary of
`evfleet simulate`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.model.config import Config
from common.model.station_report import ENERGY_EPS_KWH


@dataclass
class StayCounts:
    """Departures measured so far (the telemetry's figures)."""

    departures: int = 0
    deadline_misses: int = 0
    shortfall_kwh: float = 0.0
    left_early: int = 0
    left_early_kwh: float = 0.0
    overstays: int = 0


@dataclass(frozen=True)
class Ended:
    """The stays that ended in one batch of statuses: what the day's records count."""

    departures: int
    deadline_misses: int
    shortfall_kwh: float  # of the deadline misses


def outcome(short_kwh: np.ndarray, at_min: np.ndarray, planned_min: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(deadline miss, left early) of stays that ended at `at_min` lacking `short_kwh`, planned to `planned_min`
    (module docstring)."""
    missed = short_kwh > ENERGY_EPS_KWH
    early = missed & (at_min < planned_min)
    return missed & ~early, early


class Stays:
    """Per EV slot: when its stay began, the departure it declared, whether it overstays; and the totals."""

    def __init__(self, config: Config, n: int) -> None:
        site = config.site
        self.default_stay_min = site.default_stay_h * 60.0
        self.full_fallback = site.energy_to_full
        self.battery_kwh = site.fallback_battery_kwh(config.fleet)
        self.began_min = np.full(n, np.nan)
        self.declared_min = np.full(n, np.nan)  # NaN: no departure declared
        self.overstaying = np.zeros(n, dtype=bool)
        self.assumed_departure = np.zeros(n, dtype=bool)
        self.assumed_full = np.zeros(n, dtype=bool)
        self.total = StayCounts()

    def grow(self, n: int) -> None:
        m = self.began_min.size
        for name, fill in (("began_min", np.nan), ("declared_min", np.nan), ("overstaying", False),
                           ("assumed_departure", False), ("assumed_full", False)):
            old = getattr(self, name)
            setattr(self, name, np.concatenate([old, np.full(n - m, fill, dtype=old.dtype)]))

    def observe(self, idx: np.ndarray, rank: np.ndarray, was_plugged: np.ndarray, at_min: np.ndarray,
                plugged: np.ndarray, departure_min: np.ndarray, needed: np.ndarray,
                to_full: np.ndarray) -> tuple[np.ndarray, np.ndarray, Ended]:
        """Statuses of the slots `idx` (NaN: null); `was_plugged`: the slots were plugged before them.

        Returns the departure and energy to full the view takes (the fallbacks applied) and the stays
        that ended; `rank` orders them (ties by id) so that sums come out as the simulator's.
        """
        began = plugged & ~was_plugged
        self.began_min[idx[began]] = at_min[began]
        live = idx[plugged]
        self.overstaying[idx[began]] = False
        declared = np.where(plugged, departure_min, np.nan)
        self.declared_min[live] = declared[plugged]
        unknown = plugged & np.isnan(departure_min)
        self.assumed_departure[idx] = unknown
        departure = np.where(unknown, self.began_min[idx] + self.default_stay_min, departure_min)
        late = plugged & ~unknown & (at_min > departure_min) & ~self.overstaying[idx]
        if late.any():
            self.overstaying[idx[late]] = True
            self.total.overstays += int(np.count_nonzero(late))
        no_full = plugged & np.isnan(to_full)
        self.assumed_full[idx] = no_full
        if no_full.any():
            assumed = needed if self.full_fallback == "need" else np.maximum(self.battery_kwh, needed)
            to_full = np.where(no_full, assumed, to_full)
        return departure, to_full, self._ended(idx, rank, was_plugged & ~plugged, at_min, needed)

    def _ended(self, idx: np.ndarray, rank: np.ndarray, ended: np.ndarray, at_min: np.ndarray,
               lacked: np.ndarray) -> Ended:
        if not ended.any():
            return Ended(0, 0, 0.0)
        slots = idx[ended]
        order = np.argsort(rank[ended], kind="stable")
        slots, short = slots[order], lacked[ended][order]
        miss, early = outcome(short, at_min[ended][order], self.planned_min(slots))
        t = self.total
        t.departures += int(slots.size)
        t.deadline_misses += int(np.count_nonzero(miss))
        t.left_early += int(np.count_nonzero(early))
        shortfall = float(short[miss].sum())
        t.shortfall_kwh += shortfall
        t.left_early_kwh += float(short[early].sum())
        self.overstaying[slots] = False
        return Ended(int(slots.size), int(np.count_nonzero(miss)), shortfall)

    def planned_min(self, slots: np.ndarray) -> np.ndarray:
        """The departure the controller planned the slots' stays with: declared, or the site's default stay."""
        declared = self.declared_min[slots]
        return np.where(np.isnan(declared), self.began_min[slots] + self.default_stay_min, declared)

    def fallbacks(self, plugged: np.ndarray) -> dict[str, int]:
        """Plugged EVs on each fallback now (telemetry)."""
        n = self.began_min.size
        out = {"departure": int(np.count_nonzero(self.assumed_departure & plugged[:n])),
               "energy_to_full": int(np.count_nonzero(self.assumed_full & plugged[:n]))}
        return {k: v for k, v in out.items() if v}
