"""The aggregator's status intake: a slot per EV id, and the statuses of a step held until the core applies them.

Statuses come in three formats: `EVStatus` one by one (a station), `StatusRows` (per-EV statuses the bus `Inbox`
drained together) and `EVStatusColumns` (a gateway's columnar batch). A slot is given to an EV id in order of
first appearance (the simulator's id order), so the fleet view grows when an EV never seen appears; the tie ranks
("ties by id") are recomputed once before the view is next used. Of several statuses of one EV in a step the
latest wins, whatever their formats. `apply` hands every pending status to the core as columns (`Take`), in one
order: rows, then single messages, then columnar batches.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from common.wire.columns import EVStatusColumns
from common.wire.messages import EVStatus
from common.wire.rows import StatusRows


class Take(Protocol):
    """Where applied statuses go (`AggregatorCore._take`): slots `idx` and their fields as columns (NaN: null)."""

    def __call__(self, idx: np.ndarray, time_s: np.ndarray, plugged: np.ndarray, departure_s: np.ndarray,
                 needed: np.ndarray, to_full: np.ndarray, power: np.ndarray, max_kw: np.ndarray, min_kw: np.ndarray,
                 modulating: np.ndarray, soc: np.ndarray, station: list[str] | None = None,
                 loop: tuple[np.ndarray, np.ndarray] | None = None,
                 driver: list[str | None] | None = None) -> None: ...


ROW_FIELDS = ("time", "plugged", "departure", "energy_needed_kwh", "energy_to_full_kwh", "power_kw", "max_power_kw",
              "min_power_kw", "modulating", "soc")


class StatusIntake:
    """Slots per EV id, who each EV's statuses came from, and the statuses not yet applied."""

    def __init__(self, n: int, grow: Callable[[int], None]) -> None:
        """`n` slots to begin with; `grow(n)`: the core grows its per-slot state (view, stays …) to `n` slots."""
        self._grow_core = grow
        self.ids: list[str] = []
        self.slot_of: dict[str, int] = {}
        self.gateway: list[str | None] = []  # the gateway that sent a slot's last single status, None: a station
        self.source: list[str] = []  # presence id of each slot: the station_id, or the gateway_id of its batches
        self.col_gw = np.full(n, -1, dtype=np.int64)  # columnar gateway of each slot (index into col_names), −1 none
        self.col_names: list[str] = []
        self.station_of: dict[int, str] = {}  # slot → station id, of the slots a closed loop ever flagged
        self._col_slots: dict[str, tuple[list[str], np.ndarray]] = {}  # gateway → (its last id list, slots)
        self._pending: dict[int, EVStatus] = {}
        self._pending_rows: list[tuple[np.ndarray, StatusRows]] = []  # applied before `_pending` (later ones win)
        self._pending_cols: list[tuple[np.ndarray, EVStatusColumns]] = []
        self._ranks_stale = False

    # -- statuses in ---------------------------------------------------------------------------------------------

    def on_status(self, msg: EVStatus, gateway: str | None = None) -> None:
        slot = self.slot_of.get(msg.ev_id)
        if slot is None:
            self._new_slots([msg.ev_id])
            slot = self.slot_of[msg.ev_id]
        self.gateway[slot] = gateway
        self.source[slot] = gateway if gateway is not None else msg.station_id
        self.col_gw[slot] = -1
        self._pending[slot] = msg  # the latest status of the step wins

    def on_status_rows(self, rows: StatusRows) -> None:
        """Per-EV statuses drained together (`common.wire.bus.Inbox`): `on_status` of each row, folded at the
        tick as columns. A later row of the same EV wins, as a later message does."""
        get = self.slot_of.get
        new = [e for e in dict.fromkeys(rows.ev_id) if get(e) is None]
        if new:
            self._new_slots(new)
        slot_of = self.slot_of
        idx = np.fromiter((slot_of[e] for e in rows.ev_id), dtype=np.int64, count=len(rows))
        gateway, source, pending = self.gateway, self.source, self._pending
        for s, station in zip(idx.tolist(), rows.station_id, strict=True):
            gateway[s] = None
            source[s] = station
            if pending:
                pending.pop(s, None)  # an earlier message of the same EV this step: this row wins
        self.col_gw[idx] = -1
        self._pending_rows.append((idx, rows))

    def on_status_columns(self, msg: EVStatusColumns) -> None:
        """A columnar batch: slots resolved once per id list (a gateway sends the same list every step)."""
        gw = msg.gateway_id
        cached = self._col_slots.get(gw)
        if cached is not None and cached[0] == msg.ev_id:
            idx = cached[1]
        else:
            new = [e for e in dict.fromkeys(msg.ev_id) if e not in self.slot_of]
            if new:
                self._new_slots(new)
            idx = np.fromiter((self.slot_of[e] for e in msg.ev_id), dtype=np.int64, count=len(msg.ev_id))
            if gw not in self.col_names:
                self.col_names.append(gw)
            code = self.col_names.index(gw)
            for s in idx.tolist():
                self.gateway[s] = None
                self.source[s] = gw
            self.col_gw[idx] = code
            self._col_slots[gw] = (list(msg.ev_id), idx)
        self._pending_cols.append((idx, msg))

    def drop_sources(self, source_ids: set[str] | frozenset[str]) -> np.ndarray:
        """The slots of stations or gateways that are gone (presence); their statuses still pending are dropped
        (they were sent before the station died)."""
        slots = np.array([s for s, src in enumerate(self.source) if src in source_ids], dtype=np.int64)
        if slots.size == 0:
            return slots
        for s in slots.tolist():
            self._pending.pop(s, None)
        self._pending_rows = [(idx[keep], rows.take(keep)) for idx, rows in self._pending_rows
                              if (keep := ~np.isin(idx, slots)).any()]
        self._pending_cols = [(idx, m) for idx, m in self._pending_cols if m.gateway_id not in source_ids]
        return slots

    # -- slots ---------------------------------------------------------------------------------------------------

    def _new_slots(self, ev_ids: list[str]) -> None:
        """Slots for EVs never seen, in the given order; the tie ranks are recomputed once."""
        need = len(self.ids) + len(ev_ids)
        if need > self.col_gw.size:
            n = max(16, self.col_gw.size)
            while n < need:
                n *= 2
            self._grow_core(n)
            self.col_gw = np.concatenate([self.col_gw, np.full(n - self.col_gw.size, -1, dtype=np.int64)])
        for ev_id in ev_ids:
            self.slot_of[ev_id] = len(self.ids)
            self.ids.append(ev_id)
            self.gateway.append(None)
            self.source.append("")
        self._ranks_stale = True  # recomputed once before the view is used (10,000 new EVs: one sort)

    def _rank_ids(self, tie_rank: np.ndarray) -> None:
        # "Ties by id": the rank of every known id in sorted order (ids are zero-padded in the sim).
        self._ranks_stale = False
        known = len(self.ids)
        order = sorted(range(known), key=self.ids.__getitem__)
        rank = np.empty(known, dtype=np.int64)
        rank[order] = np.arange(known)
        tie_rank[:known] = rank
        tie_rank[known:] = np.arange(known, tie_rank.size)

    # -- statuses out: applied at the step ------------------------------------------------------------------------

    def apply(self, tie_rank: np.ndarray, take: Take) -> None:
        """Every pending status into `take`, the view's `tie_rank` brought up to date first."""
        if self._ranks_stale:
            self._rank_ids(tie_rank)
        self._apply_rows(take)
        self._apply_statuses(take)
        self._apply_columns(take)

    def _apply_rows(self, take: Take) -> None:
        if not self._pending_rows:
            return
        batches, self._pending_rows = self._pending_rows, []
        idx = np.concatenate([i for i, _ in batches])
        cols = {name: np.concatenate([getattr(r, name) for _, r in batches]) for name in ROW_FIELDS}
        stations = [s for _, r in batches for s in r.station_id]
        drivers = [d for _, r in batches for d in r.driver_id]
        # The latest row of each EV (unique over the reversed order keeps the last occurrence), unless a message
        # of its own came after it (still in `_pending`: an earlier one was dropped as the row came).
        _, first = np.unique(idx[::-1], return_index=True)
        last = np.sort(idx.size - 1 - first)
        if self._pending:
            last = last[~np.isin(idx[last], np.fromiter(self._pending, dtype=np.int64, count=len(self._pending)))]
        if last.size < idx.size:
            idx = idx[last]
            cols = {k: v[last] for k, v in cols.items()}
            stations = [stations[i] for i in last.tolist()]
            drivers = [drivers[i] for i in last.tolist()]
        take(idx, *(cols[name] for name in ROW_FIELDS), stations, driver=drivers)

    def _apply_statuses(self, take: Take) -> None:
        if not self._pending:
            return
        idx = np.fromiter(self._pending.keys(), dtype=np.int64, count=len(self._pending))
        msgs = list(self._pending.values())
        self._pending = {}
        nan = np.nan
        take(
            idx, np.array([m.time for m in msgs], dtype=np.float64), np.array([m.plugged for m in msgs], dtype=bool),
            np.array([nan if m.departure is None else m.departure for m in msgs], dtype=np.float64),
            np.array([m.energy_needed_kwh for m in msgs], dtype=np.float64),
            np.array([nan if m.energy_to_full_kwh is None else m.energy_to_full_kwh for m in msgs], dtype=np.float64),
            np.array([m.power_kw for m in msgs], dtype=np.float64),
            np.array([m.max_power_kw for m in msgs], dtype=np.float64),
            np.array([m.min_power_kw for m in msgs], dtype=np.float64),
            np.array([m.modulating for m in msgs], dtype=bool),
            np.array([nan if m.soc is None else m.soc for m in msgs], dtype=np.float64),
            [m.station_id for m in msgs],
            driver=[m.driver_id for m in msgs],
        )

    def _apply_columns(self, take: Take) -> None:
        for idx, msg in self._pending_cols:
            n = len(msg.ev_id)
            loop = None
            if msg.not_following is not None or msg.not_drawing is not None:  # a gateway's closed loop speaks
                loop = (msg.column("not_following"), msg.column("not_drawing"))
                for i in np.flatnonzero(loop[0] | loop[1]).tolist():
                    self.station_of[int(idx[i])] = msg.station_id[i]
            take(idx, np.full(n, msg.time), msg.column("plugged"), msg.column("departure"),
                 msg.column("energy_needed_kwh"), msg.column("energy_to_full_kwh"), msg.column("power_kw"),
                 msg.column("max_power_kw"), msg.column("min_power_kw"), msg.column("modulating"),
                 msg.column("soc"), msg.station_id, loop, driver=msg.driver_id)
        self._pending_cols = []
