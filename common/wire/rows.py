"""Rows of per-EV messages that arrived together (`StatusRows`, `CommandRows`): a receiver's view, not a wire
message."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class Rows:
    """Per-EV messages of one type that arrived together, checked as columns (`common.wire.fast.ROW_DECODERS`);
    null is NaN.

    Not a wire message: how a receiver holds a step's worth of per-EV statuses or commands without a
    model object each (10,000 EVs send one each per step). Row i arrived on `keys[i]`.
    """

    keys: list[str]
    seq: list[int]
    time: np.ndarray

    def __len__(self) -> int:
        return len(self.keys)

    def take(self, mask: np.ndarray) -> Rows:
        """The rows where `mask` holds."""
        idx = np.flatnonzero(mask).tolist()
        return type(self)(**{f.name: ([v[i] for i in idx] if isinstance(v := getattr(self, f.name), list)
                                      else v[mask]) for f in fields(self)})


@dataclass(frozen=True)
class StatusRows(Rows):
    """`EVStatus` messages as rows (`status_rows`)."""

    ev_id: list[str]
    station_id: list[str]
    plugged: np.ndarray
    departure: np.ndarray
    energy_needed_kwh: np.ndarray
    energy_to_full_kwh: np.ndarray
    power_kw: np.ndarray
    max_power_kw: np.ndarray
    min_power_kw: np.ndarray
    modulating: np.ndarray
    soc: np.ndarray
    driver_id: list[str | None]  # None: not known


@dataclass(frozen=True)
class CommandRows(Rows):
    """`ChargeCommand` messages as rows (`command_rows`)."""

    ev_id: list[str]
    power_kw: np.ndarray
    forced: np.ndarray
    valid_until: np.ndarray
