"""The typed msgspec decoders (`common.wire.fast`) against the pydantic models, the contract: drawn valid and
invalid messages get the same verdict from both paths, the same values where accepted and the same reason (and
words) where refused — one at a time, and many at a time as rows."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.wire import fast
from common.wire.columns import ChargeCommandColumns, EVStatusColumns
from common.wire.messages import (
    INT64_MAX,
    MAX_EV_KW,
    MAX_EV_KWH,
    MAX_TIME_S,
    ChargeCommand,
    ChargeCommandBatch,
    EVStatus,
    EVStatusBatch,
    Message,
    MessageError,
    encode,
    pack,
)
from common.wire.messages import decode as model_decode
from tests.wire.test_codec_fuzz import FUZZ, _packable_ints, _scalars, charge_commands, ev_statuses, msgpack_objects

# More examples than the codec's fuzz: each is a fraction of a millisecond, and an edge must be drawn to be seen.
MANY = settings(FUZZ, max_examples=FUZZ.max_examples * 6)

_BOUNDS = {"seq": INT64_MAX, "time": MAX_TIME_S, "departure": MAX_TIME_S, "valid_until": MAX_TIME_S,
           "energy_needed_kwh": MAX_EV_KWH, "energy_to_full_kwh": MAX_EV_KWH, "power_kw": MAX_EV_KW,
           "max_power_kw": MAX_EV_KW, "min_power_kw": MAX_EV_KW, "soc": 1.0}
_IDS = ("ev_id", "station_id")
_FLAGS = ("plugged", "modulating", "forced")
_bad_ids = st.sampled_from(["", "a" * 128, "a" * 129, "a/b", "x\n", "é", "ev*", "ev$1", " ev", "ev#1", "ev?", "ok"])
_anything = _scalars | st.floats(min_value=-1, max_value=2) | st.integers(-3, 3) | st.lists(_packable_ints, max_size=2)


def _edges(name: str) -> st.SearchStrategy[Any]:
    """What a field's own checks hinge on: its bounds and just beyond, −0, NaN, ±inf, the wrong kinds of number;
    an id's pattern; a flag's look-alikes."""
    if name in _IDS:
        return _bad_ids
    if name == "driver_id":  # an id, or null
        return _bad_ids | st.sampled_from([None, 7, "d-1"])
    if name in _FLAGS:
        return st.sampled_from([True, False, 0, 1, None, "true", b"\x01", 1.0])
    if name == "v":
        return st.sampled_from([1, 2, 0, True, 1.0, "1", None])
    b = _BOUNDS[name]
    close = [b, float(b), math.nextafter(float(b), math.inf), b + 1, 2 * b, 0, 0.0, -0.0, -1e-300, -1,
             math.nan, math.inf, -math.inf, None, True]
    if name == "seq":
        close += [INT64_MAX + 1, 2**64 - 1, 3.0]
    packable = [x for x in close if not isinstance(x, int) or -(2**63) <= x < 2**64]  # what msgpack can carry
    return st.sampled_from(packable)


def _value(name: str) -> st.SearchStrategy[Any]:
    return _edges(name) | _anything


def _verdict(data: bytes, model: type[Message]) -> Message | tuple[str, str]:
    try:
        return model_decode(data, model)
    except MessageError as exc:
        return exc.reason, str(exc)


@st.composite
def payloads(draw: st.DrawFn, model: type[Message]) -> bytes:
    """A valid message of `model`, or one broken in one of the ways a sender can break it."""
    msg = draw(ev_statuses() if model is EVStatus else charge_commands())
    raw: dict[str, Any] = msgpack.unpackb(encode(msg))
    names = list(model.model_fields)
    how = draw(st.sampled_from(["valid", "edge", "edge", "edge", "edge", "value", "values", "delete", "unknown",
                                "duplicate", "bytes", "object", "truncated", "trailing", "cross", "cross", "utf8"]))
    if how == "utf8":  # a string field (or key) whose bytes are not UTF-8: msgpack's str, with a bad byte in it
        name = draw(st.sampled_from(["ev_id", "station_id" if model is EVStatus else "ev_id"]))
        raw[name] = "\ufffe" + draw(st.sampled_from(["", "x"]))
        data = msgpack.packb(raw, use_bin_type=True)
        bad = draw(st.sampled_from([b"\xca", b"\xff", b"\xc0"]))
        return data.replace("\ufffe".encode(), b"\xe2" + bad + b"\x80", 1)
    if how == "edge":  # one field at one of its edges: where a bound or a type rule of the two paths could part
        name = draw(st.sampled_from(names))
        raw[name] = draw(_edges(name))
    elif how == "value":
        name = draw(st.sampled_from(names))
        raw[name] = draw(_value(name))
    elif how == "values":  # several faults at once: the first the model finds is the reason
        for name in draw(st.lists(st.sampled_from(names), min_size=2, max_size=4)):
            raw[name] = draw(_value(name))
    elif how == "delete":
        for name in draw(st.lists(st.sampled_from(names), min_size=1, max_size=3, unique=True)):
            del raw[name]
    elif how == "unknown":
        raw[draw(st.text(max_size=8).filter(lambda k: k not in names))] = draw(_scalars)
    elif how == "duplicate":  # a key twice: the later value counts, in both decoders
        name = draw(st.sampled_from(names))
        body = b"".join(msgpack.packb(k) + msgpack.packb(v) for k, v in raw.items())
        return (msgpack.packb({**raw, "\x00": 0})[:1] + body + msgpack.packb(name)  # map header of n + 1 entries
                + msgpack.packb(draw(_value(name))))
    elif how == "bytes":
        return draw(st.binary(max_size=64))
    elif how == "object":
        return msgpack.packb(draw(msgpack_objects), use_bin_type=True)
    elif how in ("truncated", "trailing"):
        data = msgpack.packb(raw, use_bin_type=True)
        return data[: draw(st.integers(0, len(data) - 1))] if how == "truncated" else data + draw(st.binary(
            min_size=1, max_size=4))
    elif how == "cross":  # the models' own checks, at their edges: a need beyond the battery, min above max, expired
        near = st.sampled_from([0.0, 1e-7, 1e-6, 2e-6, 0.1, -1e-7, -0.1])
        if model is EVStatus and draw(st.booleans()):
            raw.update(plugged=draw(st.booleans()), energy_to_full_kwh=5.0, energy_needed_kwh=5.0 + draw(near),
                       min_power_kw=0.0, max_power_kw=11.0)
        elif model is EVStatus:
            raw.update(min_power_kw=11.0 + draw(near), max_power_kw=11.0)
        else:
            raw.update(time=600.0, valid_until=600.0 - draw(near))
    return msgpack.packb(raw, use_bin_type=True)


@pytest.mark.parametrize("model", [EVStatus, ChargeCommand])
@MANY
@given(data=st.data())
def test_one_message_gets_the_models_verdict_values_and_reason(model: type[Message], data: st.DataObject) -> None:
    payload = data.draw(payloads(model))
    expected = _verdict(payload, model)
    got = fast.DECODERS[model](payload)
    if isinstance(expected, Message):
        assert got is not None, payload  # what the model takes, the fast path takes
        assert got == expected and got.model_dump() == expected.model_dump()
        assert encode(got) == encode(expected)  # and sends on the same bytes
    else:
        assert got is None, (payload, expected)  # what the model refuses, the fast path refuses
    # The inbox's decode: the same message, or the model's reason and words.
    try:
        through = fast.decode(payload, model)
    except MessageError as exc:
        assert (exc.reason, str(exc)) == expected
    else:
        assert through == expected


def _row_values(rows: Any, i: int) -> dict[str, Any]:
    out = {}
    for name in rows.__dataclass_fields__:
        if name == "keys":
            continue
        x = getattr(rows, name)[i]
        if isinstance(x, np.generic):
            x = x.item()
        out[name] = None if isinstance(x, float) and math.isnan(x) else x
    return out


@pytest.mark.parametrize("model", [EVStatus, ChargeCommand])
@MANY
@given(data=st.data())
def test_many_messages_are_rows_exactly_when_the_model_takes_each(model: type[Message], data: st.DataObject) -> None:
    batch = data.draw(st.lists(payloads(model), min_size=1, max_size=5))
    verdicts = [_verdict(p, model) for p in batch]
    rows = fast.ROW_DECODERS[model]([f"k{i}" for i in range(len(batch))], batch)
    if all(isinstance(v, Message) for v in verdicts):
        assert rows is not None
        for i, msg in enumerate(verdicts):
            assert _row_values(rows, i) == {k: getattr(msg, k) for k in _row_values(rows, i)}
    else:
        assert rows is None  # the drain then goes one by one, and the model names what is wrong


def test_the_struct_fields_are_the_models() -> None:
    # A field added to a model and not to its struct (or the other way round) would be refused by one path only.
    assert list(fast.StatusFields.__struct_fields__) == list(EVStatus.model_fields)
    assert list(fast.CommandFields.__struct_fields__) == list(ChargeCommand.model_fields)


def test_ids_are_checked_together_as_one_by_one() -> None:
    good = ["ev-1", "a" * 128, "A.b:c@d+e=f_-9"]
    assert fast.valid_ids(good)
    for bad in ["", "a" * 129, "a/b", "x\n", "é", "ev*", "a b"]:
        assert not fast.valid_ids([*good, bad]), bad
        assert not fast.valid_ids([bad, *good]), bad
    assert not fast.valid_ids([])


_GOOD = {"v": 1, "seq": 0, "time": 600.0, "ev_id": "ev-1", "station_id": "wb-1", "plugged": True, "departure": None,
         "energy_needed_kwh": 5.0, "energy_to_full_kwh": 5.0, "power_kw": 0.0, "max_power_kw": 11.0,
         "min_power_kw": 0.0, "modulating": False, "soc": None}


@pytest.mark.parametrize("change", [{"energy_needed_kwh": 5.0 + d} for d in (0.0, 1e-6, 2e-6, 1e-3)]
                         + [{"energy_needed_kwh": 5.0 + d, "plugged": False} for d in (2e-6, 1.0)]
                         + [{"min_power_kw": 11.0 + d} for d in (0.0, 1e-9, 1.0)])
def test_the_models_own_checks_at_their_edges_in_both_paths(change: dict) -> None:
    raw = dict(_GOOD, **change)
    data = msgpack.packb(raw)
    expected = _verdict(data, EVStatus)
    assert (fast.status(data) is None) == (not isinstance(expected, Message))
    rows = fast.status_rows(["a", "b"], [msgpack.packb(_GOOD), data])
    assert (rows is None) == (not isinstance(expected, Message))


@FUZZ
@given(obj=msgpack_objects | st.dictionaries(st.text(max_size=40), msgpack_objects | st.floats().map(np.float64),
                                             max_size=6))
def test_pack_makes_msgpacks_bytes(obj: Any) -> None:
    """`pack` (msgspec's encoder) sends what `msgpack.packb` would: the same bytes, so nothing on the wire moves."""
    try:
        expected = msgpack.packb(obj, use_bin_type=True)
    except (TypeError, ValueError, OverflowError):
        return
    assert pack(obj) == expected


@FUZZ
@given(cmd=charge_commands())
def test_a_command_payload_is_the_bytes_of_its_map(cmd: ChargeCommand) -> None:
    from services.aggregator.charge_commands import Command

    fields = cmd.model_dump()
    assert list(Command._fields) == list(fields)  # the aggregator's tuple is the model's order
    payload = fast.command_payload(*Command(**fields))
    assert payload == pack(fields) == msgpack.packb(fields, use_bin_type=True)
    assert fast.command(payload) == cmd


@st.composite
def batch_payloads(draw: st.DrawFn, model: type[Message]) -> bytes:
    """A valid list batch, or one broken at the top or in one item (an item's `v` may be left out: valid)."""
    from tests.wire.test_codec_fuzz import command_batches, status_batches

    msg = draw(status_batches() if model is EVStatusBatch else command_batches())
    raw: dict[str, Any] = msgpack.unpackb(encode(msg))
    name, item = ("statuses", EVStatus) if model is EVStatusBatch else ("commands", ChargeCommand)
    items = raw[name]
    how = draw(st.sampled_from(["valid", "item_v", "item_edge", "item_edge", "item_unknown", "twice", "gateway",
                                "top_edge", "not_a_list", "unknown"]))
    if how == "item_v" and items:  # left out, or what the model's Literal[1] makes of look-alikes
        i, v = draw(st.integers(0, len(items) - 1)), draw(st.sampled_from([None, True, False, 1.0, 2, "1", 1.5]))
        if v is None:
            del items[i]["v"]
        else:
            items[i]["v"] = v
    elif how == "item_edge" and items:
        i, field = draw(st.integers(0, len(items) - 1)), draw(st.sampled_from(list(item.model_fields)))
        items[i][field] = draw(_edges(field))
    elif how == "item_unknown" and items:
        items[0]["extra"] = 1
    elif how == "twice" and items:
        items.append(dict(items[0]))
    elif how == "gateway":
        raw["gateway_id"] = draw(_bad_ids)
    elif how == "top_edge":
        field = draw(st.sampled_from(["v", "seq", "time"]))
        raw[field] = draw(_edges(field))
    elif how == "not_a_list":
        raw[name] = draw(_scalars)
    elif how == "unknown":
        raw["ev_id"] = ["a"]  # a columnar batch's key: the pair's rule picks the columns, which refuse it
    return msgpack.packb(raw, use_bin_type=True)


@pytest.mark.parametrize(("model", "pair"), [(EVStatusBatch, (EVStatusBatch, EVStatusColumns)),
                                             (ChargeCommandBatch, (ChargeCommandBatch, ChargeCommandColumns))])
@MANY
@given(data=st.data())
def test_a_list_batch_gets_the_models_verdict_values_and_reason(model: type[Message], pair: tuple,
                                                                data: st.DataObject) -> None:
    payload = data.draw(batch_payloads(model))
    for target in (model, pair):  # alone, and on a gateway's key as the services subscribe
        try:
            expected: Message | tuple[str, str] = model_decode(payload, target)
        except MessageError as exc:
            expected = (exc.reason, str(exc))
        try:
            got: Message | tuple[str, str] = fast.decode(payload, target)
        except MessageError as exc:
            got = (exc.reason, str(exc))
        assert got == expected
        if isinstance(expected, Message):
            assert type(got) is type(expected) and encode(got) == encode(expected)  # type: ignore[arg-type]
    verdict = fast.DECODERS[model](payload)
    assert (verdict is None) == (not isinstance(_verdict(payload, model), Message))
