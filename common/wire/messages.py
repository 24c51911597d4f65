"""The wire contract of docs/design.md §8: the per-EV and batch messages, their bounds and a msgpack codec.

Every message is a msgpack map with `v` (schema version), `seq` (per publisher, increasing) and
`time` (epoch seconds; simulated time in sim mode). The field names are the contract a station
gateway in any language codes against; `evfleet schema --out DIR` writes one JSON Schema per
message (`common.wire.schema`). Decoding bytes that are not a valid message raises `MessageError`,
always with a reason from `REASONS` (the bucket telemetry counts) and a human message naming the field.
The columnar batches of large gateways are in `common.wire.columns`; a receiver's rows of per-EV
messages in `common.wire.rows`.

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
`soc`, `driver_id`. A departure already past is a driver who stays on: accepted, and served as due now.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import msgpack
import msgspec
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


def invalid(reason: str, detail: str) -> PydanticCustomError:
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


def check_unique(ids: list[str], name: str) -> None:
    if len(set(ids)) == len(ids):  # the common case: one C-speed pass
        return
    seen: set[str] = set()
    for e in ids:
        if e in seen:
            raise invalid("duplicate_id", f"{name}: {e!r} more than once")
        seen.add(e)


def check_stay(needed: float, to_full: float | None, at: str = "") -> None:
    """What a plugged EV must not claim: a need that does not fit the battery (where the battery is known).

    Why reject rather than repair: which of the two numbers is wrong cannot be told, and either
    steers the fleet's decision (`t_r` from the need, `T` from the room). A null departure or
    energy to full is not an error but an unknown: the aggregator applies the site's fallbacks.
    """
    if to_full is not None and needed > to_full + ENERGY_TOL_KWH:
        raise invalid("inconsistent", f"energy_needed_kwh{at}: {needed!r} > energy_to_full_kwh {to_full!r}")


def check_powers(low: float, high: float, at: str = "") -> None:
    if low > high:
        raise invalid("inconsistent", f"min_power_kw{at}: {low!r} > max_power_kw {high!r}")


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
    driver_id: Id | None = Field(default=None, description="The driver's id or token where the station knows one "
                                 "(a replay's userID, an OCPP idToken / 1.6 idTag), one key-expression chunk: a "
                                 "token that is not one goes as its stable hash "
                                 "(`common.model.driver_ids.driver_key`). "
                                 "Sent while plugged; what was known at plug-in is what counts. Null: not known.")

    @model_validator(mode="after")
    def _check_plugged(self) -> EVStatus:
        check_powers(self.min_power_kw, self.max_power_kw)
        if self.plugged:
            check_stay(self.energy_needed_kwh, self.energy_to_full_kwh)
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
            raise invalid("expired", f"valid_until: {self.valid_until!r} is before time {self.time!r}")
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
            raise invalid("out_of_range", f"the schedule ends at {end:g}, beyond {MAX_TIME_S:g}")
        if self.price is not None and len(self.price) != len(self.values_kw):
            raise invalid("inconsistent", f"{len(self.price)} prices for {len(self.values_kw)} values")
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
        check_unique([s.ev_id for s in self.statuses], "statuses.ev_id")
        return self


class ChargeCommandBatch(Message):
    """Aggregator → gateway: the commands of the gateway's EVs for one step, in one message."""

    kind: ClassVar[str] = "charge_command_batch"

    gateway_id: Id
    commands: list[ChargeCommand] = Field(max_length=MAX_BATCH)

    @model_validator(mode="after")
    def _check_ids(self) -> ChargeCommandBatch:
        check_unique([c.ev_id for c in self.commands], "commands.ev_id")
        return self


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
