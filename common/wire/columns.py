"""Columnar batches, the fast path for large gateways: `EVStatusColumns` and `ChargeCommandColumns`, and the
column codecs they are built from.

One message carries many EVs column by column: ids as lists of strings, numbers as msgpack `bin`
holding n little-endian float64 (or n uint8 for booleans), NaN where the per-EV message has null.
Validation is vectorised and checks what the per-EV models of `common.wire.messages` check, with the
same reasons: no per-EV model is built on either side.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from pydantic import Field, model_validator

from common.wire.messages import (
    ENERGY_TOL_KWH,
    MAX_BATCH,
    MAX_EV_KW,
    MAX_EV_KWH,
    MAX_TIME_S,
    Id,
    Message,
    check_powers,
    check_stay,
    check_unique,
    invalid,
)

F64 = np.dtype("<f8")


def f64_bytes(values: np.ndarray) -> bytes:
    """A column as the wire's n little-endian float64."""
    return np.ascontiguousarray(values, dtype=F64).tobytes()


def u8_bytes(values: np.ndarray) -> bytes:
    return np.ascontiguousarray(values, dtype=np.uint8).tobytes()


def _column(data: bytes, dtype: np.dtype, n: int, name: str) -> np.ndarray:
    size = np.dtype(dtype).itemsize
    if len(data) != n * size:
        raise invalid("column_length", f"{name}: {len(data)} bytes for {n} EVs (expected {n} × {size})")
    return np.frombuffer(data, dtype=dtype)


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def _bool_column(data: bytes, n: int, name: str) -> np.ndarray:
    col = _column(data, np.uint8, n, name)
    bad = col > 1
    if bad.any():
        i = _first(bad)
        raise invalid("wrong_type", f"{name}[{i}]: {int(col[i])} is not 0 or 1")
    return col.astype(bool)


def _bounded_column(data: bytes, n: int, name: str, high: float, nullable: bool = False) -> np.ndarray:
    """A float64 column of finite numbers in [0, high] (NaN too, for null, when `nullable`)."""
    col = _column(data, F64, n, name)
    bad = ~((col >= 0) & (col <= high))  # NaN compares false: rejected too, unless it means null
    if nullable:
        bad &= ~np.isnan(col)
    if bad.any():
        i = _first(bad)
        raise invalid("out_of_range", f"{name}[{i}]: {float(col[i])!r} is not a number in [0, {high:g}]")
    return col


def _check_lengths(ids: list[str], other: list[str], name: str) -> None:
    if len(other) != len(ids):
        raise invalid("column_length", f"{name}: {len(other)} ids for {len(ids)} EVs")


_F64_DOC = "n little-endian float64 as msgpack bin"
_KW_DOC = f", kW in [0, {MAX_EV_KW:g}]"
_KWH_DOC = f", kWh in [0, {MAX_EV_KWH:g}]"


class EVStatusColumns(Message):
    """Gateway → aggregator: the statuses of n EVs at one instant, column by column (`EVStatus` per index).

    Numbers are msgpack `bin` of n little-endian float64 (`plugged`, `modulating`: n uint8, 0 or 1); NaN
    stands for null (a departure not declared, an energy to full or SOC a station cannot read). Each EV
    at most once; the checks of `EVStatus` hold per index. `min_power_kw` and `modulating` may be left
    out (0 kW, on/off), and `driver_id` (a list of ids or null, as `ev_id`; absent: none known). A gateway
    that sends these receives `ChargeCommandColumns`.
    """

    kind: ClassVar[str] = "ev_status_columns"

    gateway_id: Id
    ev_id: list[Id] = Field(max_length=MAX_BATCH, description="The EVs, one per index of every column.")
    station_id: list[Id] = Field(max_length=MAX_BATCH)
    plugged: bytes = Field(description="n uint8 (0/1) as msgpack bin.")
    departure: bytes = Field(description=_F64_DOC + f"; epoch s in [0, {MAX_TIME_S:g}], or NaN (not declared).")
    energy_needed_kwh: bytes = Field(description=_F64_DOC + _KWH_DOC + ", at most `energy_to_full_kwh` when plugged.")
    energy_to_full_kwh: bytes = Field(description=_F64_DOC + _KWH_DOC + ", or NaN (not known).")
    power_kw: bytes = Field(description=_F64_DOC + _KW_DOC + ".")
    max_power_kw: bytes = Field(description=_F64_DOC + _KW_DOC + ".")
    soc: bytes = Field(description=_F64_DOC + ", 0–1 or NaN.")
    min_power_kw: bytes | None = Field(default=None, description=_F64_DOC + _KW_DOC + ", at most `max_power_kw`; "
                                       "absent: 0.")
    modulating: bytes | None = Field(default=None, description="n uint8 (0/1) as msgpack bin; absent: all on/off.")
    # The gateway's closed loop (docs/ocpp.md): what a station does against the limit it holds. Absent: all 0.
    not_following: bytes | None = Field(default=None, description="n uint8 (0/1) as msgpack bin: the station draws "
                                        "beyond the limit in force (its power_kw is a load the aggregator cannot "
                                        "move); absent: all 0.")
    not_drawing: bytes | None = Field(default=None, description="n uint8 (0/1) as msgpack bin: the EV takes nothing "
                                      "under a positive limit while it still needs energy (SuspendedEV); absent: "
                                      "all 0.")
    driver_id: list[Id | None] | None = Field(default=None, max_length=MAX_BATCH, description="`EVStatus.driver_id` "
                                              "per index (null: not known); absent: none known.")

    @model_validator(mode="after")
    def _check_columns(self) -> EVStatusColumns:
        ids = self.ev_id
        n = len(ids)
        _check_lengths(ids, self.station_id, "station_id")
        if self.driver_id is not None:
            _check_lengths(ids, self.driver_id, "driver_id")
        check_unique(ids, "ev_id")
        plugged = _bool_column(self.plugged, n, "plugged")
        needed = _bounded_column(self.energy_needed_kwh, n, "energy_needed_kwh", MAX_EV_KWH)
        to_full = _bounded_column(self.energy_to_full_kwh, n, "energy_to_full_kwh", MAX_EV_KWH, nullable=True)
        _bounded_column(self.power_kw, n, "power_kw", MAX_EV_KW)
        high = _bounded_column(self.max_power_kw, n, "max_power_kw", MAX_EV_KW)
        for name in ("modulating", "not_following", "not_drawing"):
            if getattr(self, name) is not None:
                _bool_column(getattr(self, name), n, name)
        if self.min_power_kw is not None:
            low = _bounded_column(self.min_power_kw, n, "min_power_kw", MAX_EV_KW)
            bad = low > high
            if bad.any():
                i = _first(bad)
                check_powers(float(low[i]), float(high[i]), f"[{i}] ({ids[i]!r})")
        soc = _column(self.soc, F64, n, "soc")
        bad = (soc < 0) | (soc > 1)  # NaN (null) compares false; ±inf is caught
        if bad.any():
            i = _first(bad)
            raise invalid("out_of_range", f"soc[{i}] ({ids[i]!r}): {float(soc[i])!r} is outside 0–1")
        dep = _column(self.departure, F64, n, "departure")
        null = np.isnan(dep)
        bad = ~null & ~((dep >= 0) & (dep <= MAX_TIME_S))
        if bad.any():
            i = _first(bad)
            raise invalid("out_of_range", f"departure[{i}] ({ids[i]!r}): {float(dep[i])!r} is not an epoch in range")
        # The per-EV check of a plugged EV, vectorised; the first offender is named (NaN: unknown, no check).
        over = plugged & (needed > to_full + ENERGY_TOL_KWH)
        if over.any():
            i = _first(over)
            check_stay(float(needed[i]), float(to_full[i]), f"[{i}] ({ids[i]!r})")
        return self

    def column(self, name: str) -> np.ndarray:
        """A numeric column as a read-only numpy array (bool for `plugged`, `modulating` and the closed loop's
        flags); an optional column left out reads as its default (0 kW, on/off, 0)."""
        n = len(self.ev_id)
        if name in ("plugged", "modulating", "not_following", "not_drawing"):
            data = getattr(self, name)
            return np.zeros(n, dtype=bool) if data is None else _column(data, np.uint8, n, name).astype(bool)
        data = getattr(self, name)
        return np.zeros(n) if data is None else _column(data, F64, n, name)


class ChargeCommandColumns(Message):
    """Aggregator → gateway: the commands of n of its EVs for one step, column by column."""

    kind: ClassVar[str] = "charge_command_columns"

    gateway_id: Id
    ev_id: list[Id] = Field(max_length=MAX_BATCH)
    power_kw: bytes = Field(description=_F64_DOC + _KW_DOC + ".")
    forced: bytes = Field(description="n uint8 (0/1) as msgpack bin.")
    valid_until: bytes = Field(description=_F64_DOC + f"; epoch s in [0, {MAX_TIME_S:g}], not before `time`.")

    @model_validator(mode="after")
    def _check_columns(self) -> ChargeCommandColumns:
        ids = self.ev_id
        n = len(ids)
        check_unique(ids, "ev_id")
        _bounded_column(self.power_kw, n, "power_kw", MAX_EV_KW)
        _bool_column(self.forced, n, "forced")
        until = _bounded_column(self.valid_until, n, "valid_until", MAX_TIME_S)
        expired = until < self.time
        if expired.any():
            i = _first(expired)
            raise invalid("expired", f"valid_until[{i}] ({ids[i]!r}): {float(until[i])!r} is before time {self.time!r}")
        return self

    def column(self, name: str) -> np.ndarray:
        n = len(self.ev_id)
        if name == "forced":
            return _column(self.forced, np.uint8, n, name).astype(bool)
        return _column(getattr(self, name), F64, n, name)
