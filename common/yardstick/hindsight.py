"""A driver model that knows when every driver really leaves: the bound of what predictions are worth
(docs/design.md §9.7).

`KnownStays` is a `StayPredictor` whose every quantile of a stay is its real length, read from the
site's `SessionTable` (the replay's own stays). Dispatch given it plans with the real departures (never
later than declared, as with any belief): what a perfect driver model could give. With `who_only`, the
levels above the median answer the declared stay instead, so a late planning quantile keeps the
critical set and the count on the declarations while an early priority quantile ranks the EVs by
their real departures: "who gets the power" with perfect knowledge, "how much" as without it.
"""

from __future__ import annotations

import numpy as np

from common.control.beliefs import StayFacts, StayPredictor
from common.model.history import SessionTable


class KnownStays:
    """Quantiles of each stay's length that are all its real length (`who_only`: up to the median)."""

    def __init__(self, table: SessionTable, like: StayPredictor, who_only: bool = False) -> None:
        self.levels = tuple(like.levels)
        self.like, self.who_only = like, who_only
        self._real_h = {(s, float(a)): (d - a) / 60.0
                        for s, a, d in zip(table.station_id, table.arrive_min.tolist(), table.depart_min.tolist(),
                                               strict=True)}
        self.unknown = 0  # stays asked for that the table does not hold (answered with the declared stay)

    def stay_quantiles(self, facts: StayFacts) -> np.ndarray:
        real = np.array([self._real_h.get((s, float(a)), np.nan)
                         for s, a in zip(facts.station, facts.arrival_min.tolist(), strict=True)], dtype=np.float64)
        missing = np.isnan(real)
        self.unknown += int(missing.sum())
        real = np.where(missing, facts.declared_h, real)
        out = np.repeat(real[:, None], len(self.levels), axis=1)
        if self.who_only:
            out[:, np.asarray(self.levels) > 0.5] = np.maximum(real, facts.declared_h)[:, None]
        return out

    def arrivals_kwh(self) -> np.ndarray:
        return self.like.arrivals_kwh()
