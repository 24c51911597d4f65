"""The wire contract of docs/design.md §8: pydantic models, a msgpack codec and the JSON Schema export.

Every message is a msgpack map with `v` (schema version), `seq` (per publisher, increasing) and
`time` (epoch seconds; simulated time in sim mode). The field names are the contract a station
gateway in any language codes against; `evfleet schema --out DIR` writes one JSON Schema per
message. Decoding bytes that are not a valid message raises `MessageError`, always with a reason
from `REASONS` (the bucket telemetry counts) and a human message naming the field.

Time stamps (*our choice*, the same for every interval quantity):

- `EVStatus.time` is the instant the status describes; `power_kw` is the mean power the EV drew
  over the metering interval that ended then (one simulation step in sim mode), so an EV that
  has just unplugged still reports the energy of its last interval.
- `PVSample.time` is the *start* of the interval `[time, time + interval_s)` whose mean power it
  carries; a consumer uses it once the interval has ended.

Beyond types and ranges the models check what a broken or hostile sender could otherwise slip into
the aggregator's state (*our choice*): a plugged EV needs no more energy than fits; a station's
minimum power is not above its maximum; a command is not expired when sent; ids are unique within
a batch; numbers stay within bounds that keep every sum over a fleet finite and every integer
within msgpack's int64; lists and maps have a size cap.

What a real station may not know is `null`, never a guess on the wire (docs/design.md §9): the
declared departure (the site's default stay applies), `energy_to_full_kwh` (the site's fallback),
`soc`. A departure already past is a driver who stays on: accepted, and served as due now.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import msgpack
import msgspec
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_serializer, model_validator
from pydantic_core import PydanticCustomError

from common.model.validation import first_error

SCHEMA_VERSION = 1

# -- bounds ---------------------------------------------------------------------------------------
#
# Sanity bounds, not physics: far beyond any real vehicle or site, so only a unit error or a hostile
# sender reaches them, yet small enough that sums over a million EVs and their squares (rewards)
# stay finite, and that every time stamp converts to a datetime in any zone (the monitor does).

INT64_MAX = 2**63 - 1  # msgpack's and numpy's integers: a bigger seq or count cannot be stored or packed
MAX_TIME_S = 1e11  # epoch seconds, about year 5138
MAX_EV_KW = 1e4  # one EV: 10 MW (megawatt charging peaks at 3.75 MW)
MAX_EV_KWH = 1e4  # one EV: 10 MWh (the largest truck packs hold about 1 MWh)
MAX_SITE_KW = 1e9  # one PV feed: 1 TW
MAX_PRICE = 1e6  # currency per kWh: beyond any market cap (negative prices are real)
MAX_BATCH = 1_000_000  # EVs in one batch: the CLI's fleet limit (`--evs`), as the simulator sends one batch
MAX_ENTRIES = 1_000  # entries of a telemetry map (a handful of features, reasons, flags)
MAX_TEXT = 4_096  # characters of a telemetry string (a policy name may carry a model path)
ENERGY_TOL_KWH = 1e-6  # energy_needed may exceed energy_to_full by float noise, no more

# -- rejection reasons ----------------------------------------------------------------------------

REASONS: dict[str, str] = {
    "not_msgpack": "the bytes are not one msgpack object",
    "not_a_map": "msgpack, but not a map",
    "version": "`v` is missing or not a supported schema version",
    "unknown_field": "a key the message type does not have",
    "missing_field": "a required key is absent",
    "wrong_type": "a value of the wrong type (a string for a number, a boolean byte other than 0 or 1, …)",
    "out_of_range": "a number outside its range: negative, NaN or infinite, SOC outside 0–1, beyond a bound",
    "invalid_id": "an id that is not one key-expression chunk (1–128 of A-Z a-z 0-9 _ . : @ + = -)",
    "too_large": "a list, map or string beyond its size cap",
    "column_length": "columnar batch: a column or id list whose length disagrees with `ev_id`",
    "duplicate_id": "a batch names the same EV twice",
    "inconsistent": "a plugged EV that needs more energy (`energy_needed_kwh`) than fits (`energy_to_full_kwh`), "
                    "or a station whose `min_power_kw` is above its `max_power_kw`",
    "expired": "a command whose `valid_until` is before its `time`",
    "invalid_value": "any other invalid value",
}

# pydantic's error types → our reasons; `_reason` adds the *_type / *_parsing families and the fallback.
_PYDANTIC_REASONS = {
    "extra_forbidden": "unknown_field",
    "missing": "missing_field",
    "int_from_float": "wrong_type",
    "greater_than": "out_of_range",
    "greater_than_equal": "out_of_range",
    "less_than": "out_of_range",
    "less_than_equal": "out_of_range",
    "finite_number": "out_of_range",
    "string_pattern_mismatch": "invalid_id",  # only ids have a pattern
    "too_long": "too_large",
    "string_too_long": "too_large",
    "literal_error": "version",  # only `v` is a literal (a batch item's, the outer one is checked first)
}


def _reason(error_type: str) -> str:
    if error_type in REASONS:  # raised by our validators with the reason as its type
        return error_type
    if error_type in _PYDANTIC_REASONS:
        return _PYDANTIC_REASONS[error_type]
    if error_type.endswith(("_type", "_parsing")):
        return "wrong_type"
    return "invalid_value"


def _error(reason: str, detail: str) -> PydanticCustomError:
    """A validation error whose pydantic type is our reason (the detail goes through the context so
    that braces in it are not read as a template)."""
    assert reason in REASONS, reason
    return PydanticCustomError(reason, "{detail}", {"detail": detail})


# An id becomes one chunk of a key expression: no '/', and none of zenoh's wildcard or
# verbatim characters, or a station could subscribe or publish for other EVs by accident.
_ID_PATTERN = r"^[A-Za-z0-9_.:@+=-]{1,128}$"
_ID_RE = re.compile(_ID_PATTERN)
Id = Annotated[str, Field(pattern=_ID_PATTERN, description="One key-expression chunk: no '/', '*', '$', '?', '#'.")]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Count = Annotated[int, Field(ge=0, le=INT64_MAX)]
Epoch = Annotated[float, Field(ge=0, le=MAX_TIME_S, allow_inf_nan=False)]
EVPower = Annotated[float, Field(ge=0, le=MAX_EV_KW, allow_inf_nan=False)]
EVEnergy = Annotated[float, Field(ge=0, le=MAX_EV_KWH, allow_inf_nan=False)]
Text = Annotated[str, Field(max_length=MAX_TEXT)]


class MessageError(ValueError):
    """Bytes that are not a valid message of the expected type; the message says why.

    `reason` is a short bucket for counting rejections (`Telemetry.rejected`), one of `REASONS`.
    """

    def __init__(self, message: str, reason: str = "invalid_value") -> None:
        super().__init__(message)
        self.reason = reason


class Message(BaseModel):
    """Fields every message carries."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    kind: ClassVar[str] = "message"

    v: Literal[1] = Field(default=SCHEMA_VERSION, description="Schema version.")
    seq: Count = Field(description="Per-publisher sequence number, increasing.")
    time: Epoch = Field(description="Epoch seconds (simulated time in sim mode).")


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def _check_unique(ids: list[str], name: str) -> None:
    if len(set(ids)) == len(ids):  # the common case: one C-speed pass
        return
    seen: set[str] = set()
    for e in ids:
        if e in seen:
            raise _error("duplicate_id", f"{name}: {e!r} more than once")
        seen.add(e)


def _check_stay(needed: float, to_full: float | None, at: str = "") -> None:
    """What a plugged EV must not claim: a need that does not fit the battery (where the battery is known).

    Why reject rather than repair: which of the two numbers is wrong cannot be told, and either
    steers the fleet's decision (`t_r` from the need, `T` from the room). A null departure or
    energy to full is not an error but an unknown: the aggregator applies the site's fallbacks.
    """
    if to_full is not None and needed > to_full + ENERGY_TOL_KWH:
        raise _error("inconsistent", f"energy_needed_kwh{at}: {needed!r} > energy_to_full_kwh {to_full!r}")


def _check_powers(low: float, high: float, at: str = "") -> None:
    if low > high:
        raise _error("inconsistent", f"min_power_kw{at}: {low!r} > max_power_kw {high!r}")


class EVStatus(Message):
    """Station → aggregator: what a station knows about the EV plugged into it (docs/gateways.md).

    Plugged: `energy_needed_kwh` ≤ `energy_to_full_kwh` where the latter is known. Unplugged: the
    departure and energy to full are ignored (the aggregator keeps the last plugged ones), and
    `energy_needed_kwh` is what the stay that just ended still lacked when the EV left.
    """

    kind: ClassVar[str] = "ev_status"

    ev_id: Id
    station_id: Id
    plugged: bool
    departure: Epoch | None = Field(
        default=None, description="Declared departure, epoch s; null: not declared (the site's default stay "
                                  "applies). Already past while plugged: the driver stays on (served as due now)."
    )
    energy_needed_kwh: EVEnergy = Field(
        description="Plugged: energy still needed to reach this stay's target (at most `energy_to_full_kwh`). "
                    "Unplugged: what the stay still lacked when the EV left (0 when it reached its target)."
    )
    energy_to_full_kwh: EVEnergy | None = Field(
        description="Energy to a full battery; null where the station cannot tell (the site's fallback applies).")
    power_kw: EVPower = Field(description="Mean power drawn over the metering interval that ended at `time`.")
    max_power_kw: EVPower = Field(description="The most the station can deliver to this EV.")
    min_power_kw: EVPower = Field(default=0.0, description="The least a modulating station delivers while it "
                                  "charges (IEC 61851: 6 A); at most `max_power_kw`.")
    modulating: bool = Field(default=False, description="The station follows a kW limit between `min_power_kw` "
                             "and `max_power_kw`; false: it charges at `max_power_kw` or not at all.")
    soc: float | None = Field(default=None, ge=0, le=1, description="0–1, or null where the station cannot read it.")

    @model_validator(mode="after")
    def _check_plugged(self) -> EVStatus:
        _check_powers(self.min_power_kw, self.max_power_kw)
        if self.plugged:
            _check_stay(self.energy_needed_kwh, self.energy_to_full_kwh)
        return self


class PVSample(Message):
    """PV feed → aggregator: the mean output over `[time, time + interval_s)`."""

    kind: ClassVar[str] = "pv_sample"

    feed_id: Id
    power_kw: float = Field(ge=0, le=MAX_SITE_KW)
    interval_s: float = Field(gt=0, description="Length of the averaged interval, seconds.")
    weather_class: int | None = Field(
        default=None, ge=1, le=3, description="Day-ahead forecast class of the local day containing `time`."
    )
    observed_class: int | None = Field(
        default=None, ge=1, le=3, description="The day's true weather class where the feed knows it (replay, model)."
    )


class ChargeCommand(Message):
    """Aggregator → station: charge at `power_kw` until `valid_until`; then fall back to full power."""

    kind: ClassVar[str] = "charge_command"

    ev_id: Id
    power_kw: EVPower = Field(description="The kW limit: the EV's max power, a modulating station's share, or 0 "
                                          "(idle). An on/off station charges at its max for any limit above 0.")
    forced: bool = Field(description="Charging because the EV is critical (it must charge now).")
    valid_until: Epoch = Field(
        description="Epoch s, not before `time`; after it the station charges at full power (fail-safe)."
    )

    @model_validator(mode="after")
    def _check_validity(self) -> ChargeCommand:
        if self.valid_until < self.time:
            raise _error("expired", f"valid_until: {self.valid_until!r} is before time {self.time!r}")
        return self


class Tick(Message):
    """Simulator → all (sim mode): simulation step `step` starts at `time`; its statuses precede it.

    The simulator also reports the truth of the departures at this instant (for the run's summary);
    `end` marks the tick after the last simulated step. The aggregator answers each tick with a
    `Tick` on the ack key once its commands for that step are out (lockstep).
    """

    kind: ClassVar[str] = "tick"

    step: Count
    end: bool = False
    departures: Count | None = Field(default=None, description="EVs that unplugged at this instant (the simulator's "
                                     "truth, for comparison: the aggregator measures its own from the statuses).")
    deadline_misses: Count | None = Field(default=None, description="… of which below their stay's target.")
    shortfall_kwh: float | None = Field(default=None, ge=0, description="Energy the missed departures lacked.")
    statuses: Count | None = Field(default=None, description="Status messages published for this step.")
    commands: Count | None = Field(default=None, description="On the ack key: commands published for this step.")


class Telemetry(Message):
    """Aggregator → monitors, once per simulation step, when its reward is known."""

    kind: ClassVar[str] = "telemetry"

    step: Count = Field(description="Simulation step index the figures describe (starting at `time`).")
    day: Count
    state: dict[Text, float] = Field(
        max_length=MAX_ENTRIES, description="The state of the decision in force: feature name → value."
    )
    action: Count
    n_min: Count
    n_max: Count
    fleet_kw: NonNeg
    reference_kw: float | None = None
    pv_kw: float | None = None
    reward: float
    forced: Count = Field(description="EVs charging because critical.")
    n_plugged: Count
    n_charging: Count
    policy: Text
    rejected: dict[Text, Count] = Field(
        default_factory=dict, max_length=MAX_ENTRIES, description="Messages rejected so far: reason → count."
    )
    flags: dict[Text, Text] = Field(
        default_factory=dict,
        max_length=MAX_ENTRIES,
        description="Degraded conditions in force: what (pv, policy, stations, reference) → one line on why.",
    )
    # Departures as measured from the statuses, since the aggregator started (docs/design.md §9.2).
    departures: Count = Field(default=0, description="Stays that ended (an EV reported unplugged).")
    deadline_misses: Count = Field(default=0, description="Stays that ended at or after the declared departure "
                                   "below their target.")
    shortfall_kwh: NonNeg = Field(default=0.0, description="Energy the deadline misses lacked.")
    left_early: Count = Field(default=0, description="Stays that ended before the declared departure below "
                              "their target (the driver's choice, not a controller miss).")
    left_early_kwh: NonNeg = Field(default=0.0, description="Energy the early leavers lacked.")
    overstays: Count = Field(default=0, description="Stays still plugged past their declared departure.")
    fallbacks: dict[Text, Count] = Field(
        default_factory=dict, max_length=MAX_ENTRIES,
        description="Plugged EVs on a fallback now: departure (default stay), energy_to_full (site's assumption).")
    # The site's power limit (`site.max_kw`, docs/design.md §3.4) and what a portfolio splits on (§8.2).
    capped: Count = Field(default=0, description="Critical EVs the site's power limit keeps idle now.")
    max_kw: float | None = Field(default=None, ge=0, le=MAX_SITE_KW, description="The site's power limit; null: none.")
    headroom_kw: float | None = Field(default=None, ge=-MAX_SITE_KW, le=MAX_SITE_KW,
                                      description="The limit less the fleet power; null: no limit.")
    band_min_kw: float | None = Field(default=None, ge=0, le=MAX_SITE_KW, description="The decision in force's "
                                      "least power: its n_min EVs (priority order) at their max.")
    band_max_kw: float | None = Field(default=None, ge=0, le=MAX_SITE_KW, description="… and its most: n_max EVs, "
                                      "within the limit.")
    # The gateways' closed loop (docs/ocpp.md): stations not counted on now, by station id (the first MAX_ENTRIES).
    not_following: list[Id] = Field(default_factory=list, max_length=MAX_ENTRIES, description="Stations drawing "
                                    "beyond their limit: their power is a fixed load inside the band.")
    not_drawing: list[Id] = Field(default_factory=list, max_length=MAX_ENTRIES, description="Stations whose EV takes "
                                  "nothing under a positive limit while it needs energy: out of H_t.")
    fixed_kw: NonNeg = Field(default=0.0, le=MAX_SITE_KW, description="What the non-followers draw, whatever the "
                             "action.")
    # The site's own learning (`aggregator --live --learn`, docs/services.md): which model drives, the last gate.
    learning: dict[Text, Text] = Field(
        default_factory=dict, max_length=MAX_ENTRIES,
        description="The learning loop's state: model (the one driving, or greedy), explore, refit, gate (the last "
                    "decision: candidate, promoted or refused, why) → one line each; empty without --learn.")


class ReferenceSchedule(Message):
    """Operator or reference feed → aggregator: the purchased curve (a day-ahead schedule).

    `values_kw[i]` is the kW bought over `[start + i·step_s, start + (i+1)·step_s)`. A later schedule
    (higher `seq`, or a restarted feed's later `time`) replaces the curve where it overlaps it and
    leaves the rest: intraday updates send just the hours that change.
    """

    kind: ClassVar[str] = "reference_schedule"

    start: Epoch = Field(description="Epoch s at which the first value begins.")
    step_s: float = Field(gt=0, le=86_400, description="Length of each value's interval, seconds.")
    values_kw: list[Annotated[float, Field(ge=0, le=MAX_SITE_KW, allow_inf_nan=False)]] = Field(
        min_length=1, max_length=MAX_BATCH, description="kW bought over each interval.")
    # Optional, and left off the wire when unset (a feed that sends neither sends the bytes it always did).
    price: list[Annotated[float, Field(ge=-MAX_PRICE, le=MAX_PRICE, allow_inf_nan=False)] | None] | None = Field(
        default=None, max_length=MAX_BATCH, description="The energy price over each interval (currency per kWh; "
        "null: none known), as a utility sent it (OpenADR ELECTRICITY_PRICE; docs/openadr.md).")
    flag: Text | None = Field(default=None, description="A degraded condition of the feed in force (e.g. its "
                              "utility unreachable: the curve is the last accepted one); the aggregator shows it "
                              "in its telemetry flags as `reference_feed` until a schedule without one arrives.")

    @model_validator(mode="after")
    def _check_end(self) -> ReferenceSchedule:
        end = self.start + len(self.values_kw) * self.step_s
        if end > MAX_TIME_S:
            raise _error("out_of_range", f"the schedule ends at {end:g}, beyond {MAX_TIME_S:g}")
        if self.price is not None and len(self.price) != len(self.values_kw):
            raise _error("inconsistent", f"{len(self.price)} prices for {len(self.values_kw)} values")
        return self

    @model_serializer(mode="wrap")
    def _omit_unset(self, handler: Callable[[ReferenceSchedule], dict[str, Any]]) -> dict[str, Any]:
        return {k: v for k, v in handler(self).items() if v is not None or k not in ("price", "flag")}


class EVStatusBatch(Message):
    """Gateway → aggregator: the statuses of many stations at one instant in one message.

    An optional fast path for gateways (and the simulator) that serve thousands of stations; each
    item is a complete `EVStatus`, each EV at most once. A gateway that sends batches receives its
    commands batched.
    """

    kind: ClassVar[str] = "ev_status_batch"

    gateway_id: Id
    statuses: list[EVStatus] = Field(max_length=MAX_BATCH)

    @model_validator(mode="after")
    def _check_ids(self) -> EVStatusBatch:
        _check_unique([s.ev_id for s in self.statuses], "statuses.ev_id")
        return self


class ChargeCommandBatch(Message):
    """Aggregator → gateway: the commands of the gateway's EVs for one step, in one message."""

    kind: ClassVar[str] = "charge_command_batch"

    gateway_id: Id
    commands: list[ChargeCommand] = Field(max_length=MAX_BATCH)

    @model_validator(mode="after")
    def _check_ids(self) -> ChargeCommandBatch:
        _check_unique([c.ev_id for c in self.commands], "commands.ev_id")
        return self


# -- columnar batches: the fast path for large gateways -------------------------------------------
#
# One message carries many EVs column by column: ids as lists of strings, numbers as msgpack `bin`
# holding n little-endian float64 (or n uint8 for booleans), NaN where the per-EV message has null.
# Validation is vectorised and checks what the per-EV models check, with the same reasons: no
# per-EV model is built on either side.

F64 = np.dtype("<f8")


def f64_bytes(values: np.ndarray) -> bytes:
    """A column as the wire's n little-endian float64."""
    return np.ascontiguousarray(values, dtype=F64).tobytes()


def u8_bytes(values: np.ndarray) -> bytes:
    return np.ascontiguousarray(values, dtype=np.uint8).tobytes()


def _column(data: bytes, dtype: np.dtype, n: int, name: str) -> np.ndarray:
    size = np.dtype(dtype).itemsize
    if len(data) != n * size:
        raise _error("column_length", f"{name}: {len(data)} bytes for {n} EVs (expected {n} × {size})")
    return np.frombuffer(data, dtype=dtype)


def _bool_column(data: bytes, n: int, name: str) -> np.ndarray:
    col = _column(data, np.uint8, n, name)
    bad = col > 1
    if bad.any():
        i = _first(bad)
        raise _error("wrong_type", f"{name}[{i}]: {int(col[i])} is not 0 or 1")
    return col.astype(bool)


def _bounded_column(data: bytes, n: int, name: str, high: float, nullable: bool = False) -> np.ndarray:
    """A float64 column of finite numbers in [0, high] (NaN too, for null, when `nullable`)."""
    col = _column(data, F64, n, name)
    bad = ~((col >= 0) & (col <= high))  # NaN compares false: rejected too, unless it means null
    if nullable:
        bad &= ~np.isnan(col)
    if bad.any():
        i = _first(bad)
        raise _error("out_of_range", f"{name}[{i}]: {float(col[i])!r} is not a number in [0, {high:g}]")
    return col


def _check_lengths(ids: list[str], other: list[str], name: str) -> None:
    if len(other) != len(ids):
        raise _error("column_length", f"{name}: {len(other)} ids for {len(ids)} EVs")


_F64_DOC = "n little-endian float64 as msgpack bin"
_KW_DOC = f", kW in [0, {MAX_EV_KW:g}]"
_KWH_DOC = f", kWh in [0, {MAX_EV_KWH:g}]"


class EVStatusColumns(Message):
    """Gateway → aggregator: the statuses of n EVs at one instant, column by column (`EVStatus` per index).

    Numbers are msgpack `bin` of n little-endian float64 (`plugged`, `modulating`: n uint8, 0 or 1); NaN
    stands for null (a departure not declared, an energy to full or SOC a station cannot read). Each EV
    at most once; the checks of `EVStatus` hold per index. `min_power_kw` and `modulating` may be left
    out (0 kW, on/off). A gateway that sends these receives `ChargeCommandColumns`.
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

    @model_validator(mode="after")
    def _check_columns(self) -> EVStatusColumns:
        ids = self.ev_id
        n = len(ids)
        _check_lengths(ids, self.station_id, "station_id")
        _check_unique(ids, "ev_id")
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
                _check_powers(float(low[i]), float(high[i]), f"[{i}] ({ids[i]!r})")
        soc = _column(self.soc, F64, n, "soc")
        bad = (soc < 0) | (soc > 1)  # NaN (null) compares false; ±inf is caught
        if bad.any():
            i = _first(bad)
            raise _error("out_of_range", f"soc[{i}] ({ids[i]!r}): {float(soc[i])!r} is outside 0–1")
        dep = _column(self.departure, F64, n, "departure")
        null = np.isnan(dep)
        bad = ~null & ~((dep >= 0) & (dep <= MAX_TIME_S))
        if bad.any():
            i = _first(bad)
            raise _error("out_of_range", f"departure[{i}] ({ids[i]!r}): {float(dep[i])!r} is not an epoch in range")
        # The per-EV check of a plugged EV, vectorised; the first offender is named (NaN: unknown, no check).
        over = plugged & (needed > to_full + ENERGY_TOL_KWH)
        if over.any():
            i = _first(over)
            _check_stay(float(needed[i]), float(to_full[i]), f"[{i}] ({ids[i]!r})")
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
        _check_unique(ids, "ev_id")
        _bounded_column(self.power_kw, n, "power_kw", MAX_EV_KW)
        _bool_column(self.forced, n, "forced")
        until = _bounded_column(self.valid_until, n, "valid_until", MAX_TIME_S)
        expired = until < self.time
        if expired.any():
            i = _first(expired)
            raise _error("expired", f"valid_until[{i}] ({ids[i]!r}): {float(until[i])!r} is before time {self.time!r}")
        return self

    def column(self, name: str) -> np.ndarray:
        n = len(self.ev_id)
        if name == "forced":
            return _column(self.forced, np.uint8, n, name).astype(bool)
        return _column(getattr(self, name), F64, n, name)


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


@dataclass(frozen=True)
class CommandRows(Rows):
    """`ChargeCommand` messages as rows (`command_rows`)."""

    ev_id: list[str]
    power_kw: np.ndarray
    forced: np.ndarray
    valid_until: np.ndarray


MESSAGE_TYPES: tuple[type[Message], ...] = (
    EVStatus, PVSample, ChargeCommand, Tick, Telemetry, EVStatusBatch, ChargeCommandBatch, EVStatusColumns,
    ChargeCommandColumns, ReferenceSchedule,
)
M = TypeVar("M", bound=Message)


def encode(message: Message) -> bytes:
    """A message as msgpack bytes (a map of its fields)."""
    return pack(message.model_dump(mode="python"))


_PACK = msgspec.msgpack.Encoder()


def pack(fields: dict[str, Any]) -> bytes:
    """msgpack of a field map built by trusted code (the simulator's hot path skips the model).

    Only for maps produced from already-valid data; everything received is still decoded with
    `decode`, which validates. msgspec's encoder, five times msgpack's speed for the same bytes
    (tests/wire/test_fast.py); msgpack's for what msgspec does not take (a numpy scalar).
    """
    try:
        return _PACK.encode(fields)
    except TypeError:
        return msgpack.packb(fields, use_bin_type=True)


def decode(data: bytes | bytearray | memoryview, model: type[M] | tuple[type[Message], ...]) -> M:
    """Validate bytes as a `model`; raise `MessageError` with a reason from `REASONS` otherwise.

    `model` may be a tuple of types sharing a key (a gateway's list and columnar batches): the first
    whose field names cover the map's keys is used.
    """
    try:
        raw = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise MessageError(f"not msgpack: {type(exc).__name__}: {exc}", "not_msgpack") from None
    if not isinstance(raw, dict):
        raise MessageError(f"not a map but {type(raw).__name__}", "not_a_map")
    v = raw.get("v")
    if type(v) is not int or v != SCHEMA_VERSION:  # not True or 1.0: a version is an integer
        raise MessageError(f"unsupported schema version {v!r} (expected {SCHEMA_VERSION})", "version")
    if isinstance(model, tuple):
        model = next((m for m in model if raw.keys() <= m.model_fields.keys()), model[0])
    try:
        # Strict: a wire value must already have its field's msgpack type (an integer passes for a
        # number, nothing else converts: no "3" for 3, no 1 for true, no str for bin), as the schema says.
        # The validator itself: `model_validate`'s Python wrapper costs a fifth of a per-EV status's validation.
        return model.__pydantic_validator__.validate_python(raw, strict=True)
    except ValidationError as exc:
        e = exc.errors(include_url=False, include_input=False)[0]
        where, text = first_error(exc)
        msg = f"{where}: {text}" if where else text  # our model-level errors name the field themselves
        raise MessageError(f"invalid {model.kind}: {msg}", _reason(e["type"])) from None


def valid_id(text: str) -> bool:
    return bool(_ID_RE.fullmatch(text))  # fullmatch: `$` alone would let a trailing newline through


def json_schemas() -> dict[str, dict]:
    """The JSON Schema of every message, by kind.

    `v` is required (`const` 1, no default), as `decode` requires it: the Python models default it
    so that code never passes it, but a message on the wire without it is refused (`version`).
    Messages nested in a batch (`$defs`) keep it optional, as the decoder accepts them without it.
    """
    out = {}
    for model in MESSAGE_TYPES:
        schema = model.model_json_schema(mode="validation")
        schema["properties"]["v"].pop("default", None)
        schema["required"] = ["v", *(f for f in schema.get("required", []) if f != "v")]
        schema["$id"] = f"https://evfleet.dev/schema/v{SCHEMA_VERSION}/{model.kind}.json"
        schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
        schema["x-encoding"] = "msgpack map of the properties"
        out[model.kind] = schema
    return out


def write_schemas(out_dir: Path) -> list[Path]:
    """Write `<kind>.schema.json` for every message into `out_dir`; return the paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for kind, schema in json_schemas().items():
        path = out_dir / f"{kind}.schema.json"
        path.write_text(json.dumps(schema, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        paths.append(path)
    return paths
