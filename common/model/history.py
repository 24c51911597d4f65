"""The site's history: every recorded stay, on the simulation grid of a configuration (docs/design.md §9.7).

What an operator knows of the site's past: who plugged in where and when, what they declared and asked
for, when they really left and what the site delivered. The day-ahead curve and the PV plant of a replay
(`common.model.dayahead`) and the driver model (`common.learn.drivers`) read it; the sessions replay
(`common.model.sessions`) builds it from its file.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SessionTable:
    """Every usable session of the file on the configuration's grid, those before the epoch included: the
    site's history as an operator would have it (docs/design.md §9.7). Minutes are simulated minutes from the
    epoch (negative before it); sorted by station, then arrival.

    For a session the replay takes (arriving from the epoch on) the times are the replay's own; one that
    arrived before is put on the grid the same way (nearest step, a stay of one step at least)."""

    station_id: list[str]
    user_id: list[str | None]  # the driver, where the file names one
    slot: np.ndarray  # index into the replay's stations
    arrive_min: np.ndarray
    depart_min: np.ndarray  # the real departure
    declared_min: np.ndarray  # what the driver declared (or the site's default stay)
    request_kwh: np.ndarray  # what the driver asked for (or the site's default)
    assumed: np.ndarray  # bool: no user input
    max_kw: np.ndarray  # the station's power
    real_delivered_kwh: np.ndarray  # what the real site delivered (the energy the car really took there)
    replayed: np.ndarray  # bool: one of the replay's sessions (arrived from the epoch on)

    @property
    def n(self) -> int:
        return int(self.slot.size)

    @property
    def taken_kwh(self) -> np.ndarray:
        """What a stay takes when charged at once: its request, within what its station gives over the stay."""
        hours = (self.depart_min - self.arrive_min) / 60.0
        return np.minimum(self.request_kwh, self.max_kw * hours)

    def take(self, index: np.ndarray) -> SessionTable:
        """The sessions at `index`, in that order."""
        idx = np.asarray(index, dtype=np.int64)
        pick = lambda xs: [xs[i] for i in idx.tolist()]  # noqa: E731
        return SessionTable(pick(self.station_id), pick(self.user_id), self.slot[idx], self.arrive_min[idx],
                            self.depart_min[idx], self.declared_min[idx], self.request_kwh[idx], self.assumed[idx],
                            self.max_kw[idx], self.real_delivered_kwh[idx], self.replayed[idx])
