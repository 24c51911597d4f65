"""Typed msgspec decoders of the hot per-EV messages: `EVStatus` and `ChargeCommand`, one by one, many as rows, and
a gateway's list batches of them (`EVStatusBatch`, `ChargeCommandBatch`).

A site of 10,000 EVs sends 10,000 statuses per simulation step and receives as many commands. The pydantic
models of `common.wire.messages` stay the contract and the source of the JSON Schema; the structs here accept
exactly what the models accept in strict mode — the same types (an integer passes for a number, nothing else
converts), ranges, unknown and missing keys, defaults and the models' own checks — and decode msgpack into
typed values in C. tests/wire/test_fast.py draws valid and invalid messages and holds the two paths to the same
verdict and the same values.

They only accept; they never explain. Bytes they refuse go to the model (`common.wire.messages.decode`), which
names the field and the reason (`REASONS`): so a rejection reads the same whichever path saw it first, and a
broken sender costs what it always did.

Ids are checked apart from the structs: msgspec checks a `pattern` through Python's `re` string by string, which
cost more than decoding the rest of a status; one expression over a drain's ids joined does it for all
(`valid_ids`).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from operator import attrgetter
from typing import Annotated, Any, Literal, TypeVar

import msgspec
import numpy as np

from common.wire.messages import (
    ENERGY_TOL_KWH,
    INT64_MAX,
    MAX_BATCH,
    MAX_EV_KW,
    MAX_EV_KWH,
    MAX_TIME_S,
    ChargeCommand,
    ChargeCommandBatch,
    EVStatus,
    EVStatusBatch,
    Message,
    valid_id,
)
from common.wire.messages import decode as messages_decode
from common.wire.messages import pack as messages_pack
from common.wire.rows import CommandRows, Rows, StatusRows

# The models' bounds (`Count`, `Epoch`, `EVPower`, `EVEnergy`, `soc`): NaN and ±inf fail them as there.
_Count = Annotated[int, msgspec.Meta(ge=0, le=INT64_MAX)]
_Epoch = Annotated[float, msgspec.Meta(ge=0, le=MAX_TIME_S)]
_Power = Annotated[float, msgspec.Meta(ge=0, le=MAX_EV_KW)]
_Energy = Annotated[float, msgspec.Meta(ge=0, le=MAX_EV_KWH)]
_Soc = Annotated[float, msgspec.Meta(ge=0, le=1)]


class StatusFields(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, gc=False):
    """`EVStatus` as msgspec decodes it, its fields in the model's order (ids unchecked: `valid_ids`). `v` is
    required, as `decode` requires it."""

    v: Literal[1]
    seq: _Count
    time: _Epoch
    ev_id: str
    station_id: str
    plugged: bool
    departure: _Epoch | None = None
    energy_needed_kwh: _Energy
    energy_to_full_kwh: _Energy | None
    power_kw: _Power
    max_power_kw: _Power
    min_power_kw: _Power = 0.0
    modulating: bool = False
    soc: _Soc | None = None
    driver_id: str | None = None


class CommandFields(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    """`ChargeCommand` as msgspec decodes it; positional too, in the model's order, so that a sender encodes one
    from its own tuple (`command_payload`)."""

    v: Literal[1]
    seq: _Count
    time: _Epoch
    ev_id: str
    power_kw: _Power
    forced: bool
    valid_until: _Epoch


# `v` of an item inside a list batch: the model's `Literal[1]` there takes 1, 1.0 and true (the outer `v` is checked
# as an integer by `decode`), may be left out, and is stored as 1 (`_batch`).
_ItemV = int | float | bool


class BatchStatusFields(StatusFields, kw_only=True, gc=False):
    """An `EVStatus` inside an `EVStatusBatch` (its `v`: `_ItemV`)."""

    v: _ItemV = 1


class BatchCommandFields(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, gc=False):
    """A `ChargeCommand` inside a `ChargeCommandBatch` (its `v`: `_ItemV`)."""

    v: _ItemV = 1
    seq: _Count
    time: _Epoch
    ev_id: str
    power_kw: _Power
    forced: bool
    valid_until: _Epoch


class StatusBatchFields(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, gc=False):
    """`EVStatusBatch`."""

    v: Literal[1]
    seq: _Count
    time: _Epoch
    gateway_id: str
    statuses: Annotated[list[BatchStatusFields], msgspec.Meta(max_length=MAX_BATCH)]


class CommandBatchFields(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, gc=False):
    """`ChargeCommandBatch`."""

    v: Literal[1]
    seq: _Count
    time: _Epoch
    gateway_id: str
    commands: Annotated[list[BatchCommandFields], msgspec.Meta(max_length=MAX_BATCH)]


_ID_CLASS = "[A-Za-z0-9_.:@+=-]{1,128}"  # `common.wire.messages._ID_PATTERN` without its anchors
# Ids joined by a newline (no id holds one): every id one chunk of 1–128 allowed characters.
_IDS_RE = re.compile(f"{_ID_CLASS}(?:\n{_ID_CLASS})*")


def valid_ids(ids: list[str]) -> bool:
    """Whether every one of `ids` is a valid id (`common.wire.messages.valid_id`), in one pass over them all."""
    return bool(ids) and _IDS_RE.fullmatch("\n".join(ids)) is not None


M = TypeVar("M", bound=Message)


def _model(model: type[M], struct: msgspec.Struct) -> M:
    """The pydantic model of checked values, built as `model_construct` builds one (without validating them
    again; every field counted as set), at a fifth of its cost."""
    m = model.__new__(model)
    object.__setattr__(m, "__dict__", msgspec.structs.asdict(struct))
    object.__setattr__(m, "__pydantic_fields_set__", set(model.model_fields))
    object.__setattr__(m, "__pydantic_extra__", None)
    object.__setattr__(m, "__pydantic_private__", None)
    return m


_STATUS = msgspec.msgpack.Decoder(StatusFields)
_COMMAND = msgspec.msgpack.Decoder(CommandFields)


def _status_ok(s: StatusFields) -> bool:
    """`EVStatus`'s own checks beyond its fields' (its ids, `_check_powers`, `_check_stay`)."""
    return (valid_id(s.ev_id) and valid_id(s.station_id) and s.min_power_kw <= s.max_power_kw
            and (s.driver_id is None or valid_id(s.driver_id))
            and not (s.plugged and s.energy_to_full_kwh is not None
                     and s.energy_needed_kwh > s.energy_to_full_kwh + ENERGY_TOL_KWH))


_ENCODER = msgspec.msgpack.Encoder()


def command_payload(*fields: Any) -> bytes:
    """The msgpack map of a `ChargeCommand` from its field values in the model's order (v, seq, time, ev_id,
    power_kw, forced, valid_until), built by trusted code: the bytes `pack` makes of the same map, without the
    map (tests/wire/test_fast.py)."""
    try:
        return _ENCODER.encode(CommandFields(*fields))
    except TypeError:  # a value msgspec does not encode (a numpy scalar): the map, as `pack` takes it
        return messages_pack(dict(zip(CommandFields.__struct_fields__, fields, strict=True)))


# What msgspec raises on bytes it refuses: its own errors, and UnicodeDecodeError for a string that is not UTF-8.
REFUSED = (msgspec.MsgspecError, ValueError)


def _command_ok(c: CommandFields | BatchCommandFields) -> bool:
    """`ChargeCommand`'s own checks beyond its fields' (its id, `_check_validity`)."""
    return valid_id(c.ev_id) and c.valid_until >= c.time


def status(data: bytes | bytearray | memoryview) -> EVStatus | None:
    """The `EVStatus` in `data`, or None when the model would refuse it (`decode` then says why)."""
    try:
        s = _STATUS.decode(data)
    except REFUSED:
        return None
    return _model(EVStatus, s) if _status_ok(s) else None


def command(data: bytes | bytearray | memoryview) -> ChargeCommand | None:
    """The `ChargeCommand` in `data`, or None when the model would refuse it."""
    try:
        c = _COMMAND.decode(data)
    except REFUSED:
        return None
    return _model(ChargeCommand, c) if _command_ok(c) else None


_STATUS_BATCH = msgspec.msgpack.Decoder(StatusBatchFields)
_COMMAND_BATCH = msgspec.msgpack.Decoder(CommandBatchFields)


def _batch(model: type[M], item: type[Message], decoder: msgspec.msgpack.Decoder, name: str,
           item_ok: Callable[[Any], bool], data: bytes | bytearray | memoryview) -> M | None:
    """A gateway's list batch and its items as models, or None when the model would refuse it: each item
    checked as its model, the gateway's id, each EV at most once."""
    try:
        b = decoder.decode(data)
    except REFUSED:
        return None
    items = getattr(b, name)
    ids = [x.ev_id for x in items]
    if (not valid_id(b.gateway_id) or not all(x.v == 1 for x in items) or not all(map(item_ok, items))
            or len(set(ids)) != len(ids)):
        return None
    for x in items:
        x.v = 1
    m = model.__new__(model)
    values = msgspec.structs.asdict(b)
    values[name] = [_model(item, x) for x in items]
    object.__setattr__(m, "__dict__", values)
    object.__setattr__(m, "__pydantic_fields_set__", set(model.model_fields))
    object.__setattr__(m, "__pydantic_extra__", None)
    object.__setattr__(m, "__pydantic_private__", None)
    return m


def status_batch(data: bytes | bytearray | memoryview) -> EVStatusBatch | None:
    """The `EVStatusBatch` in `data`, or None when the model would refuse it."""
    return _batch(EVStatusBatch, EVStatus, _STATUS_BATCH, "statuses", _status_ok, data)


def command_batch(data: bytes | bytearray | memoryview) -> ChargeCommandBatch | None:
    """The `ChargeCommandBatch` in `data`, or None when the model would refuse it."""
    return _batch(ChargeCommandBatch, ChargeCommand, _COMMAND_BATCH, "commands", _command_ok, data)


# -- rows: the per-EV messages of a drain, together -------------------------------------------------------------

_STATUS_NUMS = ("time", "departure", "energy_needed_kwh", "energy_to_full_kwh", "power_kw", "max_power_kw",
                "min_power_kw", "soc")
_STATUS_COLS = ("seq", "ev_id", "station_id", "plugged", "modulating", "driver_id", *_STATUS_NUMS)
_COMMAND_COLS = ("seq", "time", "ev_id", "power_kw", "forced", "valid_until")


def _columns(decoder: msgspec.msgpack.Decoder, names: tuple[str, ...], datas: list[bytes]) -> dict[str, list] | None:
    """The payloads decoded one by one (each its own msgpack object, as the one-by-one path takes them), as
    columns; None when any is not valid. A list per column, not a tuple per row: thousands of short-lived rows
    would wake the garbage collector, which then walks the service's whole heap."""
    try:
        structs = list(map(decoder.decode, datas))
    except REFUSED:
        return None
    return {name: list(map(attrgetter(name), structs)) for name in names} if structs else None


def status_rows(keys: list[str], datas: list[bytes]) -> StatusRows | None:
    """Per-EV status payloads as columns when every one of them is a valid `EVStatus`; None otherwise (the caller
    then decodes them one by one, which names what is wrong). Null is NaN."""
    c = _columns(_STATUS, _STATUS_COLS, datas)
    if c is None or not (valid_ids(ev_id := c["ev_id"]) and valid_ids(station := c["station_id"])):
        return None
    drivers = c["driver_id"]
    named = [d for d in drivers if d is not None]
    if named and not valid_ids(named):
        return None
    nums = {name: np.array(c[name], dtype=np.float64) for name in _STATUS_NUMS}  # None → NaN
    plugged = np.array(c["plugged"], dtype=bool)
    if np.count_nonzero(nums["min_power_kw"] > nums["max_power_kw"]):
        return None
    if np.count_nonzero(plugged & (nums["energy_needed_kwh"] > nums["energy_to_full_kwh"] + ENERGY_TOL_KWH)):
        return None  # NaN (not known): no check, as in the model
    return StatusRows(keys=keys, seq=c["seq"], ev_id=ev_id, station_id=station, plugged=plugged,
                      modulating=np.array(c["modulating"], dtype=bool), driver_id=drivers, **nums)


def command_rows(keys: list[str], datas: list[bytes]) -> CommandRows | None:
    """`status_rows` for `ChargeCommand`."""
    c = _columns(_COMMAND, _COMMAND_COLS, datas)
    if c is None or not valid_ids(ev_id := c["ev_id"]):
        return None
    t, until = np.array(c["time"], dtype=np.float64), np.array(c["valid_until"], dtype=np.float64)
    if np.count_nonzero(until < t):
        return None
    return CommandRows(keys=keys, seq=c["seq"], time=t, ev_id=ev_id,
                       power_kw=np.array(c["power_kw"], dtype=np.float64),
                       forced=np.array(c["forced"], dtype=bool), valid_until=until)


# The per-EV messages a receiver may take many at a time as rows (common.wire.bus.Inbox), and one at a time.
ROW_DECODERS: dict[type[Message], Callable[[list[str], list[bytes]], Rows | None]] = {
    EVStatus: status_rows, ChargeCommand: command_rows,
}
DECODERS: dict[type[Message], Callable[[Any], Message | None]] = {
    EVStatus: status, ChargeCommand: command, EVStatusBatch: status_batch, ChargeCommandBatch: command_batch,
}


def decode(data: bytes | bytearray | memoryview, model: type[M] | tuple[type[Message], ...]) -> M:
    """`common.wire.messages.decode`, through the typed decoder where `model` has one: the same message, or the
    same `MessageError` (the model's, which explains)."""
    # A gateway's key takes its list batch or its columns (`decode` picks by the map's keys): a list batch the
    # struct takes has only the batch's keys, which `decode` would pick too.
    fast = DECODERS.get(model[0] if isinstance(model, tuple) else model)  # type: ignore[arg-type]
    if fast is not None and (msg := fast(data)) is not None:
        return msg  # type: ignore[return-value]
    return messages_decode(data, model)
