"""The aggregator's view of the fleet: the latest report of every EV, nothing else.

The in-process simulator and the aggregator service both feed this class, so the state the
learner sees is built from the same observation either way (docs/design.md §4): an EV on the road
reports nothing, so its last reported energies stand.
"""

from __future__ import annotations

import numpy as np

from common.model.station_report import Report


class FleetView:
    """Arrays over the EVs the aggregator knows, in a fixed order (index = EV slot).

    `tie_rank` orders EVs for dispatch ties ("ties by id"): the in-process fleet's slot order is
    its id order; a service that learns EVs as they appear sets the rank of their ids.
    `min_power_kw` and `modulating` describe each EV's station (docs/design.md §9.3). `target_kw`
    is not a report: it is the fleet power the decision in force aims at (its signal over the
    control step), set by the controller, which a modulating marginal EV fills up to (dispatch).

    Stays: `declared_min` is the departure last reported (the driver's declaration, the promise);
    `departure_min` is the one dispatch plans with — the same, unless the controller believes an earlier
    one (`common.control.beliefs`). `stay_no` counts each slot's stays (a slot that was not plugged and
    now is begins one); `arrived_min` (when the reports are timed), `first_need_kwh`, `station_id` and
    `driver_id` are what was known at the stay's plug-in.

    `not_following` and `not_drawing` are what a gateway's closed loop says of a plugged EV's station
    (`Report`): neither is counted on as controllable (`common.control.state.fleet_sets` leaves them out of
    V); a non-follower's metered power is `fixed_kw`, a load inside the band and under the site limit.
    """

    ARRAYS = ("known", "plugged", "departure_min", "energy_needed_kwh", "energy_to_full_kwh", "max_power_kw",
              "min_power_kw", "modulating", "declared_min", "arrived_min", "first_need_kwh", "stay_no",
              "not_following", "not_drawing", "fixed_kw")

    def __init__(self, n: int) -> None:
        self.n = n
        self.known = np.zeros(n, dtype=bool)
        self.plugged = np.zeros(n, dtype=bool)
        self.departure_min = np.zeros(n)
        self.energy_needed_kwh = np.zeros(n)
        self.energy_to_full_kwh = np.zeros(n)
        self.max_power_kw = np.zeros(n)
        self.min_power_kw = np.zeros(n)
        self.modulating = np.zeros(n, dtype=bool)
        self.not_following = np.zeros(n, dtype=bool)
        self.not_drawing = np.zeros(n, dtype=bool)
        self.fixed_kw = np.zeros(n)
        self.tie_rank = np.arange(n)
        self.target_kw: float | None = None
        self.declared_min = np.zeros(n)
        self.arrived_min = np.full(n, np.nan)
        self.first_need_kwh = np.zeros(n)
        self.stay_no = np.zeros(n, dtype=np.int64)
        self.station_id: list[str | None] = [None] * n
        self.driver_id: list[str | None] = [None] * n

    def apply(self, report: Report, idx: np.ndarray | None = None, at_min: float | np.ndarray | None = None) -> None:
        """Apply the reports of the EVs at `idx` (all when None); `report` arrays match `idx`; `at_min`: when they
        were reported (simulated minutes; None: not timed, so a stay's plug-in time stays unknown).

        Energies and departure of an unplugged EV are kept as last reported.
        """
        p = np.asarray(report.plugged, dtype=bool)
        if idx is None:  # every slot (the in-process fleet's, each step): whole-array copies, no index lists
            ids = None
            began = p & ~(self.plugged & self.known)

            def put(dst: np.ndarray, src: np.ndarray) -> None:  # where plugged
                np.copyto(dst, src, where=p)

            def put_all(dst: np.ndarray, src: object) -> None:
                dst[...] = src
        else:
            ids = np.asarray(idx)
            live = ids[p]
            began = p & ~(self.plugged[ids] & self.known[ids])

            def put(dst: np.ndarray, src: np.ndarray) -> None:
                dst[live] = src[p]

            def put_all(dst: np.ndarray, src: object) -> None:
                dst[ids] = src
        put_all(self.known, True)
        put_all(self.plugged, p)
        put(self.departure_min, report.departure_min)
        put(self.declared_min, report.departure_min)
        if began.any():
            self._begin(np.arange(self.n) if ids is None else ids, began, report, at_min)
        put(self.energy_needed_kwh, report.energy_needed_kwh)
        put(self.energy_to_full_kwh, report.energy_to_full_kwh)
        put(self.max_power_kw, report.max_power_kw)
        if report.min_power_kw is not None:
            put(self.min_power_kw, report.min_power_kw)
        if report.modulating is not None:
            put(self.modulating, report.modulating)
        # Flags hold while plugged, as the latest report says; a report without them clears them.
        put_all(self.not_following, p & report.not_following if report.not_following is not None else False)
        put_all(self.not_drawing, p & report.not_drawing if report.not_drawing is not None else False)
        if report.not_following is not None and report.power_kw is not None:
            following = self.not_following if ids is None else self.not_following[ids]
            put_all(self.fixed_kw, np.where(following, report.power_kw, 0.0))
        else:
            put_all(self.fixed_kw, 0.0)

    def _begin(self, ids: np.ndarray, began: np.ndarray, report: Report, at_min: float | np.ndarray | None) -> None:
        """Stays that began with these reports: what is known of them at plug-in."""
        new = ids[began]
        self.stay_no[new] += 1
        self.arrived_min[new] = np.nan if at_min is None else np.broadcast_to(at_min, began.shape)[began]
        self.first_need_kwh[new] = report.energy_needed_kwh[began]
        for name in ("station_id", "driver_id"):
            given = getattr(report, name)
            if given is not None:
                column = getattr(self, name)
                for i, j in zip(new.tolist(), np.flatnonzero(began).tolist(), strict=True):
                    column[i] = given[j]

    def grown(self, n: int) -> FleetView:
        """A view of `n` slots holding this one's EVs in its first slots (a service that meets new EVs)."""
        new = FleetView(n)
        for name in self.ARRAYS:
            getattr(new, name)[: self.n] = getattr(self, name)
        new.station_id[: self.n] = self.station_id
        new.driver_id[: self.n] = self.driver_id
        new.target_kw = self.target_kw
        return new
