"""The wire contract of DESIGN.md §8: pydantic models, a msgpack codec and the JSON Schema export.

Every message is a msgpack map with `v` (schema version), `seq` (per publisher, increasing) and
`time` (epoch seconds; simulated time in sim mode). The field names are the contract a station
gateway in any language codes against; `evfleet schema --out DIR` writes one JSON Schema per
message. Decoding bytes that are not a valid message raises `MessageError`, always with a reason.

Time stamps (*our choice*, the same for every interval quantity):

- `EVStatus.time` is the instant the status describes; `power_kw` is the mean power the EV drew
  over the metering interval that ended then (one simulation step in sim mode), so an EV that
  has just unplugged still reports the energy of its last interval.
- `PVSample.time` is the *start* of the interval `[time, time + interval_s)` whose mean power it
  carries; a consumer uses it once the interval has ended.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

SCHEMA_VERSION = 1

# An id becomes one chunk of a key expression: no '/', and none of zenoh's wildcard or
# verbatim characters, or a station could subscribe or publish for other EVs by accident.
_ID_PATTERN = r"^[A-Za-z0-9_.:@+=-]{1,128}$"
_ID_RE = re.compile(_ID_PATTERN)
Id = Annotated[str, Field(pattern=_ID_PATTERN, description="One key-expression chunk: no '/', '*', '$', '?', '#'.")]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class MessageError(ValueError):
    """Bytes that are not a valid message of the expected type; the message says why.

    `reason` is a short bucket for counting rejections (`Telemetry.rejected`).
    """

    def __init__(self, message: str, reason: str = "invalid") -> None:
        super().__init__(message)
        self.reason = reason


class Message(BaseModel):
    """Fields every message carries."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    kind: ClassVar[str] = "message"

    v: Literal[1] = Field(default=SCHEMA_VERSION, description="Schema version.")
    seq: int = Field(ge=0, description="Per-publisher sequence number, increasing.")
    time: float = Field(description="Epoch seconds (simulated time in sim mode).")


class EVStatus(Message):
    """Station → aggregator, every step: what a station knows about the EV plugged into it."""

    kind: ClassVar[str] = "ev_status"

    ev_id: Id
    station_id: Id
    plugged: bool
    departure: float | None = Field(default=None, description="Declared departure, epoch s (when plugged).")
    energy_needed_kwh: NonNeg = Field(description="Energy still needed to reach this stay's target.")
    energy_to_full_kwh: NonNeg = Field(description="Energy to a full battery.")
    power_kw: NonNeg = Field(description="Mean power drawn over the metering interval that ended at `time`.")
    max_power_kw: NonNeg = Field(description="The most the station can deliver to this EV.")
    soc: float | None = Field(default=None, ge=0, le=1, description="0–1, or null where the station cannot read it.")


class PVSample(Message):
    """PV feed → aggregator: the mean output over `[time, time + interval_s)`."""

    kind: ClassVar[str] = "pv_sample"

    feed_id: Id
    power_kw: NonNeg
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
    power_kw: NonNeg
    forced: bool = Field(description="Charging because the EV is critical (it must charge now).")
    valid_until: float = Field(description="Epoch s; after it the station charges at full power (fail-safe).")


class Tick(Message):
    """Simulator → all (sim mode): simulation step `step` starts at `time`; its statuses precede it.

    The simulator also reports the truth of the departures at this instant (for the run's summary);
    `end` marks the tick after the last simulated step. The aggregator answers each tick with a
    `Tick` on the ack key once its commands for that step are out (lockstep).
    """

    kind: ClassVar[str] = "tick"

    step: int = Field(ge=0)
    end: bool = False
    departures: int | None = Field(default=None, ge=0, description="EVs that unplugged at this instant.")
    deadline_misses: int | None = Field(default=None, ge=0, description="… of which below their stay's target.")
    shortfall_kwh: float | None = Field(default=None, ge=0, description="Energy the missed departures lacked.")
    statuses: int | None = Field(default=None, ge=0, description="Status messages published for this step.")
    commands: int | None = Field(default=None, ge=0, description="On the ack key: commands published for this step.")


class Telemetry(Message):
    """Aggregator → monitors, once per simulation step, when its reward is known."""

    kind: ClassVar[str] = "telemetry"

    step: int = Field(ge=0, description="Simulation step index the figures describe (starting at `time`).")
    day: int = Field(ge=0)
    state: dict[str, float] = Field(description="The state of the decision in force: feature name → value.")
    action: int = Field(ge=0)
    n_min: int = Field(ge=0)
    n_max: int = Field(ge=0)
    fleet_kw: NonNeg
    reference_kw: float | None = None
    pv_kw: float | None = None
    reward: float
    forced: int = Field(ge=0, description="EVs charging because critical.")
    n_plugged: int = Field(ge=0)
    n_charging: int = Field(ge=0)
    policy: str
    rejected: dict[str, int] = Field(default_factory=dict, description="Messages rejected so far: reason → count.")
    flags: dict[str, str] = Field(
        default_factory=dict,
        description="Degraded conditions in force: what (pv, policy, stations) → one line on why and since when.",
    )


class EVStatusBatch(Message):
    """Gateway → aggregator: the statuses of many stations at one instant in one message.

    An optional fast path for gateways (and the simulator) that serve thousands of stations; each
    item is a complete `EVStatus`. A gateway that sends batches receives its commands batched.
    """

    kind: ClassVar[str] = "ev_status_batch"

    gateway_id: Id
    statuses: list[EVStatus]


class ChargeCommandBatch(Message):
    """Aggregator → gateway: the commands of the gateway's EVs for one step, in one message."""

    kind: ClassVar[str] = "charge_command_batch"

    gateway_id: Id
    commands: list[ChargeCommand]


# -- columnar batches: the fast path for large gateways -------------------------------------------
#
# One message carries many EVs column by column: ids as lists of strings, numbers as msgpack `bin`
# holding n little-endian float64 (or n uint8 for booleans), NaN where the per-EV message has null.
# Validation is vectorised (lengths, finiteness, ranges): no per-EV model is built on either side.

F64 = np.dtype("<f8")


def f64_bytes(values: np.ndarray) -> bytes:
    """A column as the wire's n little-endian float64."""
    return np.ascontiguousarray(values, dtype=F64).tobytes()


def u8_bytes(values: np.ndarray) -> bytes:
    return np.ascontiguousarray(values, dtype=np.uint8).tobytes()


def _column(data: bytes, dtype: np.dtype, n: int, name: str) -> np.ndarray:
    if len(data) != n * np.dtype(dtype).itemsize:
        raise ValueError(f"{name}: {len(data)} bytes for {n} EVs (expected {n} × {np.dtype(dtype).itemsize})")
    return np.frombuffer(data, dtype=dtype)


_F64_DOC = "n little-endian float64 as msgpack bin"


class EVStatusColumns(Message):
    """Gateway → aggregator: the statuses of n EVs at one instant, column by column (`EVStatus` per index).

    Numbers are msgpack `bin` of n little-endian float64 (`plugged`: n uint8, 0 or 1); NaN stands for
    null (`departure` of an unplugged EV, `soc` a station cannot read). A gateway that sends these
    receives `ChargeCommandColumns`.
    """

    kind: ClassVar[str] = "ev_status_columns"

    gateway_id: Id
    ev_id: list[Id] = Field(description="The EVs, one per index of every column.")
    station_id: list[Id]
    plugged: bytes = Field(description="n uint8 (0/1) as msgpack bin.")
    departure: bytes = Field(description=_F64_DOC + "; epoch s, NaN when unplugged.")
    energy_needed_kwh: bytes = Field(description=_F64_DOC + ", ≥ 0.")
    energy_to_full_kwh: bytes = Field(description=_F64_DOC + ", ≥ 0.")
    power_kw: bytes = Field(description=_F64_DOC + ", ≥ 0.")
    max_power_kw: bytes = Field(description=_F64_DOC + ", ≥ 0.")
    soc: bytes = Field(description=_F64_DOC + ", 0–1 or NaN.")

    @model_validator(mode="after")
    def _check_columns(self) -> EVStatusColumns:
        n = len(self.ev_id)
        if len(self.station_id) != n:
            raise ValueError(f"station_id: {len(self.station_id)} ids for {n} EVs")
        plugged = _column(self.plugged, np.uint8, n, "plugged")
        if np.any(plugged > 1):
            raise ValueError("plugged: not 0 or 1")
        for name in ("energy_needed_kwh", "energy_to_full_kwh", "power_kw", "max_power_kw"):
            col = _column(getattr(self, name), F64, n, name)
            if not np.all(np.isfinite(col) & (col >= 0)):
                raise ValueError(f"{name}: not a finite number ≥ 0")
        dep = _column(self.departure, F64, n, "departure")
        if np.any(np.isinf(dep)):
            raise ValueError("departure: infinite")
        soc = _column(self.soc, F64, n, "soc")
        if np.any((soc < 0) | (soc > 1)):  # NaN (null) compares false
            raise ValueError("soc: outside 0–1")
        return self

    def column(self, name: str) -> np.ndarray:
        """A numeric column as a read-only numpy array (bool for `plugged`)."""
        n = len(self.ev_id)
        if name == "plugged":
            return _column(self.plugged, np.uint8, n, name).astype(bool)
        return _column(getattr(self, name), F64, n, name)


class ChargeCommandColumns(Message):
    """Aggregator → gateway: the commands of n of its EVs for one step, column by column."""

    kind: ClassVar[str] = "charge_command_columns"

    gateway_id: Id
    ev_id: list[Id]
    power_kw: bytes = Field(description=_F64_DOC + ", ≥ 0.")
    forced: bytes = Field(description="n uint8 (0/1) as msgpack bin.")
    valid_until: bytes = Field(description=_F64_DOC + "; epoch s.")

    @model_validator(mode="after")
    def _check_columns(self) -> ChargeCommandColumns:
        n = len(self.ev_id)
        power = _column(self.power_kw, F64, n, "power_kw")
        if not np.all(np.isfinite(power) & (power >= 0)):
            raise ValueError("power_kw: not a finite number ≥ 0")
        if np.any(_column(self.forced, np.uint8, n, "forced") > 1):
            raise ValueError("forced: not 0 or 1")
        if not np.all(np.isfinite(_column(self.valid_until, F64, n, "valid_until"))):
            raise ValueError("valid_until: not finite")
        return self

    def column(self, name: str) -> np.ndarray:
        n = len(self.ev_id)
        if name == "forced":
            return _column(self.forced, np.uint8, n, name).astype(bool)
        return _column(getattr(self, name), F64, n, name)


MESSAGE_TYPES: tuple[type[Message], ...] = (
    EVStatus, PVSample, ChargeCommand, Tick, Telemetry, EVStatusBatch, ChargeCommandBatch, EVStatusColumns,
    ChargeCommandColumns,
)
M = TypeVar("M", bound=Message)


def encode(message: Message) -> bytes:
    """A message as msgpack bytes (a map of its fields)."""
    return msgpack.packb(message.model_dump(mode="python"), use_bin_type=True)


def pack(fields: dict[str, Any]) -> bytes:
    """msgpack of a field map built by trusted code (the simulator's hot path skips the model).

    Only for maps produced from already-valid data; everything received is still decoded with
    `decode`, which validates.
    """
    return msgpack.packb(fields, use_bin_type=True)


def decode(data: bytes | bytearray | memoryview, model: type[M] | tuple[type[Message], ...]) -> M:
    """Validate bytes as a `model`; raise `MessageError` with a reason otherwise.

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
    if v != SCHEMA_VERSION:
        raise MessageError(f"unsupported schema version {v!r} (expected {SCHEMA_VERSION})", "version")
    if isinstance(model, tuple):
        model = next((m for m in model if raw.keys() <= m.model_fields.keys()), model[0])
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        e = exc.errors()[0]
        where = ".".join(str(p) for p in e["loc"]) or model.kind
        raise MessageError(f"invalid {model.kind}: {where}: {e['msg']}", f"invalid_{model.kind}") from None


def valid_id(text: str) -> bool:
    return bool(_ID_RE.match(text))


def json_schemas() -> dict[str, dict]:
    """The JSON Schema of every message, by kind."""
    out = {}
    for model in MESSAGE_TYPES:
        schema = model.model_json_schema(mode="validation")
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
