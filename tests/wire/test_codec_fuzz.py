"""Property-based fuzzing of the wire codec (issue 6, "bad input"): whatever arrives, `decode` returns a
valid message or raises `MessageError` with a known reason, never anything else; valid messages
round-trip; deterministic corruptions of a valid message are rejected with the reason they deserve.

The examples are derandomized: CI sees the same examples on every run, so a red build is a real
regression rather than a lucky draw (hypothesis' example database is no help on a fresh CI runner).
Set `EVFLEET_FUZZ_EXAMPLES=N` to explore: N examples per test, freshly drawn each run.
"""

from __future__ import annotations

import math
import os
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from common.wire.columns import ChargeCommandColumns, EVStatusColumns, f64_bytes, u8_bytes
from common.wire.messages import (
    INT64_MAX,
    MAX_EV_KW,
    MAX_EV_KWH,
    MAX_SITE_KW,
    MAX_TIME_S,
    REASONS,
    ChargeCommand,
    ChargeCommandBatch,
    EVStatus,
    EVStatusBatch,
    Message,
    MessageError,
    PVSample,
    ReferenceSchedule,
    Telemetry,
    Tick,
    decode,
    encode,
)
from common.wire.schema import MESSAGE_TYPES

_EXPLORE = os.environ.get("EVFLEET_FUZZ_EXAMPLES")
FUZZ = settings(
    deadline=None,  # the first call of a model pays pydantic's warm-up; timing is not the property
    max_examples=int(_EXPLORE) if _EXPLORE else 150,
    derandomize=_EXPLORE is None,
    suppress_health_check=[HealthCheck.too_slow],
)

# Everything a subscriber may be asked to decode: each type, and the shared gateway keys' pairs.
TARGETS: list[type[Message] | tuple[type[Message], ...]] = [
    *MESSAGE_TYPES, (EVStatusBatch, EVStatusColumns), (ChargeCommandBatch, ChargeCommandColumns),
]


def decodes_or_rejects(data: bytes, model: type[Message] | tuple[type[Message], ...]) -> Message | MessageError:
    """The property every input must have: a valid message, or `MessageError` with a reason we count."""
    try:
        msg = decode(data, model)
    except MessageError as exc:
        assert exc.reason in REASONS, exc.reason
        assert str(exc)
        return exc
    assert isinstance(msg, model)
    return msg


def reason_of(data: bytes, model: type[Message] | tuple[type[Message], ...]) -> str | None:
    out = decodes_or_rejects(data, model)
    return out.reason if isinstance(out, MessageError) else None


# -- (a), (b): garbage ---------------------------------------------------------------------------


@FUZZ
@given(data=st.binary(max_size=256))
def test_arbitrary_bytes_decode_or_raise_message_error(data: bytes) -> None:
    for model in TARGETS:
        decodes_or_rejects(data, model)


_packable_ints = st.integers(min_value=-(2**63), max_value=2**64 - 1)  # what msgpack can carry
_scalars = (st.none() | st.booleans() | _packable_ints | st.floats() | st.text(max_size=20)
            | st.binary(max_size=20))
_keys = st.text(max_size=12) | _packable_ints | st.binary(max_size=4) | st.booleans() | st.none() | st.floats()
msgpack_objects = st.recursive(
    _scalars,
    lambda children: st.lists(children, max_size=5) | st.dictionaries(_keys, children, max_size=5),
    max_leaves=20,
)
# Column bytes the arbitrary-value test may put in any field (right or wrong length, NaN, inf, …).
_column_bytes = st.lists(st.floats(), max_size=6).map(f64_bytes) | st.binary(max_size=20)


@FUZZ
@given(obj=msgpack_objects)
def test_arbitrary_msgpack_objects_decode_or_raise_message_error(obj: Any) -> None:
    data = msgpack.packb(obj, use_bin_type=True)
    for model in TARGETS:
        decodes_or_rejects(data, model)


# -- strategies of valid messages ----------------------------------------------------------------

ids = st.from_regex(r"[A-Za-z0-9_.:@+=-]{1,12}", fullmatch=True)
seqs = st.integers(min_value=0, max_value=INT64_MAX)
epochs = st.floats(min_value=0, max_value=MAX_TIME_S)
counts = st.integers(min_value=0, max_value=INT64_MAX)
finite = st.floats(allow_nan=False, allow_infinity=False)
ev_kw = st.floats(min_value=0, max_value=MAX_EV_KW)
ev_kwh = st.floats(min_value=0, max_value=MAX_EV_KWH)


@st.composite
def ev_fields(draw: st.DrawFn, time: float | None = None) -> dict[str, Any]:
    """One EV's status fields as the model takes them, valid: a plugged EV needs no more than fits (where
    that is known); a departure, an energy to full and a SOC may be unknown (null), a departure past;
    a station's minimum power is not above its maximum; an unplugged EV may carry anything in range."""
    t = draw(epochs) if time is None else time
    plugged = draw(st.booleans())
    to_full = draw(st.none() | ev_kwh)
    departure = draw(st.none() | epochs)
    needed = draw(st.floats(min_value=0, max_value=to_full) if plugged and to_full is not None else ev_kwh)
    high = draw(ev_kw)
    return {"time": t, "plugged": plugged, "departure": departure, "energy_needed_kwh": needed,
            "energy_to_full_kwh": to_full, "power_kw": draw(ev_kw), "max_power_kw": high,
            "min_power_kw": draw(st.floats(min_value=0, max_value=high)), "modulating": draw(st.booleans()),
            "soc": draw(st.none() | st.floats(min_value=0, max_value=1)), "driver_id": draw(st.none() | ids)}


@st.composite
def ev_statuses(draw: st.DrawFn, time: float | None = None) -> EVStatus:
    return EVStatus(seq=draw(seqs), ev_id=draw(ids), station_id=draw(ids), **draw(ev_fields(time)))


@st.composite
def charge_commands(draw: st.DrawFn, time: float | None = None) -> ChargeCommand:
    t = draw(epochs) if time is None else time
    return ChargeCommand(seq=draw(seqs), time=t, ev_id=draw(ids), power_kw=draw(ev_kw), forced=draw(st.booleans()),
                         valid_until=draw(st.floats(min_value=t, max_value=MAX_TIME_S)))


pv_samples = st.builds(
    PVSample, seq=seqs, time=epochs, feed_id=ids, power_kw=st.floats(min_value=0, max_value=MAX_SITE_KW),
    interval_s=st.floats(min_value=0, exclude_min=True, allow_infinity=False),
    weather_class=st.none() | st.integers(1, 3), observed_class=st.none() | st.integers(1, 3),
)
ticks = st.builds(
    Tick, seq=seqs, time=epochs, step=counts, end=st.booleans(), departures=st.none() | counts,
    deadline_misses=st.none() | counts, shortfall_kwh=st.none() | st.floats(min_value=0, allow_infinity=False),
    statuses=st.none() | counts, commands=st.none() | counts,
)
_names = st.text(max_size=16)
telemetries = st.builds(
    Telemetry, seq=seqs, time=epochs, step=counts, day=counts, state=st.dictionaries(_names, finite, max_size=10),
    action=counts, n_min=counts, n_max=counts, fleet_kw=st.floats(min_value=0, allow_infinity=False),
    reference_kw=st.none() | finite, pv_kw=st.none() | finite, reward=finite, forced=counts, n_plugged=counts,
    n_charging=counts, policy=_names, rejected=st.dictionaries(st.sampled_from(sorted(REASONS)), counts),
    flags=st.dictionaries(_names, _names, max_size=3),
)


@st.composite
def status_batches(draw: st.DrawFn) -> EVStatusBatch:
    t = draw(epochs)
    items = draw(st.lists(ev_statuses(t), max_size=5, unique_by=lambda s: s.ev_id))
    return EVStatusBatch(seq=draw(seqs), time=t, gateway_id=draw(ids), statuses=items)


@st.composite
def command_batches(draw: st.DrawFn) -> ChargeCommandBatch:
    t = draw(epochs)
    items = draw(st.lists(charge_commands(t), max_size=5, unique_by=lambda c: c.ev_id))
    return ChargeCommandBatch(seq=draw(seqs), time=t, gateway_id=draw(ids), commands=items)


def _f64(values: list[float | None]) -> bytes:
    return f64_bytes(np.array([math.nan if x is None else x for x in values], dtype=np.float64))


@st.composite
def status_columns(draw: st.DrawFn) -> EVStatusColumns:
    """n EVs valid one by one (as `ev_fields` draws them), packed column by column: null → NaN."""
    t = draw(epochs)
    evs = draw(st.lists(ids, max_size=8, unique=True))
    rows = [draw(ev_fields(t)) for _ in evs]
    col = {name: [r[name] for r in rows] for name in ("departure", "energy_needed_kwh", "energy_to_full_kwh",
                                                        "power_kw", "max_power_kw", "soc")}
    optional = {}
    if draw(st.booleans()):  # the station-kind columns may be left out
        optional = {"min_power_kw": _f64([r["min_power_kw"] for r in rows]),
                    "modulating": u8_bytes(np.array([r["modulating"] for r in rows], dtype=bool))}
    if draw(st.booleans()):  # and the drivers
        optional["driver_id"] = [r["driver_id"] for r in rows]
    return EVStatusColumns(
        seq=draw(seqs), time=t, gateway_id=draw(ids), ev_id=evs, station_id=[draw(ids) for _ in evs],
        plugged=u8_bytes(np.array([r["plugged"] for r in rows], dtype=bool)),
        **{name: _f64(values) for name, values in col.items()}, **optional,
    )


@st.composite
def command_columns(draw: st.DrawFn) -> ChargeCommandColumns:
    t = draw(epochs)
    evs = draw(st.lists(ids, max_size=8, unique=True))
    return ChargeCommandColumns(
        seq=draw(seqs), time=t, gateway_id=draw(ids), ev_id=evs,
        power_kw=_f64([draw(ev_kw) for _ in evs]), forced=u8_bytes(np.array([draw(st.booleans()) for _ in evs])),
        valid_until=_f64([draw(st.floats(min_value=t, max_value=MAX_TIME_S)) for _ in evs]),
    )


@st.composite
def reference_schedules(draw: st.DrawFn) -> ReferenceSchedule:
    step = draw(st.floats(min_value=1.0, max_value=86_400.0))
    values = draw(st.lists(st.floats(min_value=0, max_value=MAX_SITE_KW), min_size=1, max_size=8))
    start = draw(st.floats(min_value=0, max_value=MAX_TIME_S - len(values) * step))
    return ReferenceSchedule(seq=draw(seqs), time=draw(epochs), start=start, step_s=step, values_kw=values)


STRATEGIES: dict[type[Message], st.SearchStrategy[Message]] = {
    EVStatus: ev_statuses(), PVSample: pv_samples, ChargeCommand: charge_commands(), Tick: ticks,
    Telemetry: telemetries, EVStatusBatch: status_batches(), ChargeCommandBatch: command_batches(),
    EVStatusColumns: status_columns(), ChargeCommandColumns: command_columns(),
    ReferenceSchedule: reference_schedules(),
}
any_message = st.one_of(*STRATEGIES.values())


def test_every_message_type_has_a_strategy() -> None:
    assert set(STRATEGIES) == set(MESSAGE_TYPES)


# -- (c) round trip --------------------------------------------------------------------------------


@FUZZ
@given(msg=any_message)
def test_valid_messages_round_trip(msg: Message) -> None:
    assert decode(encode(msg), type(msg)) == msg


@FUZZ
@given(msg=st.one_of(STRATEGIES[EVStatusBatch], STRATEGIES[EVStatusColumns], STRATEGIES[ChargeCommandBatch],
                     STRATEGIES[ChargeCommandColumns]))
def test_shared_gateway_keys_pick_the_right_type(msg: Message) -> None:
    pair = (EVStatusBatch, EVStatusColumns) if isinstance(msg, EVStatusBatch | EVStatusColumns) else (
        ChargeCommandBatch, ChargeCommandColumns)
    assert decode(encode(msg), pair) == msg


# -- (d) mutations of a valid message --------------------------------------------------------------


@FUZZ
@given(msg=any_message, data=st.data())
def test_a_valid_message_with_fields_set_to_anything(msg: Message, data: st.DataObject) -> None:
    """Past the envelope: one to three fields of a valid message replaced by anything msgpack carries (or by
    column bytes) reach the field and model validators, the columnar ones included; they must decode or
    reject with a reason, never crash."""
    raw = _raw(msg)
    names = data.draw(st.lists(st.sampled_from(sorted(set(raw) - {"v"})), min_size=1, max_size=3, unique=True))
    for name in names:
        raw[name] = data.draw(msgpack_objects | _column_bytes, label=name)
    decodes_or_rejects(_packed(raw), type(msg))


def _raw(msg: Message) -> dict[str, Any]:
    return msgpack.unpackb(encode(msg), raw=False)


def _packed(raw: dict[str, Any]) -> bytes:
    return msgpack.packb(raw, use_bin_type=True)


@FUZZ
@given(msg=any_message, key=st.text(min_size=1, max_size=12))
def test_an_unknown_key_is_rejected(msg: Message, key: str) -> None:
    raw = _raw(msg)
    assume(key not in raw)
    assert reason_of(_packed(raw | {key: 0}), type(msg)) == "unknown_field"


@FUZZ
@given(msg=any_message, v=_scalars | st.lists(_scalars, max_size=3))  # no maps: a non-str key is not_msgpack
def test_another_version_is_rejected(msg: Message, v: Any) -> None:
    assume(not (type(v) is int and v == 1))
    assert reason_of(_packed(_raw(msg) | {"v": v}), type(msg)) == "version"


@FUZZ
@given(msg=any_message, data=st.data())
def test_a_missing_required_key_is_rejected(msg: Message, data: st.DataObject) -> None:
    required = [n for n, f in type(msg).model_fields.items() if f.is_required()]
    name = data.draw(st.sampled_from(required))
    raw = _raw(msg)
    del raw[name]
    assert reason_of(_packed(raw), type(msg)) == "missing_field"


_OUT_OF_RANGE = st.sampled_from([-1.0, -1e-300, math.nan, math.inf, -math.inf, 1e300])


@FUZZ
@given(msg=any_message, value=_OUT_OF_RANGE, data=st.data())
def test_a_number_out_of_range_is_rejected(msg: Message, value: float, data: st.DataObject) -> None:
    """One bounded scalar of the message set outside its range."""
    raw = _raw(msg)
    bounded_above = value != 1e300  # the fleet's power and a tick's shortfall have no upper bound
    scalars = [n for n in ("time", "power_kw", "energy_needed_kwh", "energy_to_full_kwh", "max_power_kw",
                           "valid_until", "fleet_kw", "shortfall_kwh")
               if isinstance(raw.get(n), float) and (bounded_above or n not in ("fleet_kw", "shortfall_kwh"))]
    name = data.draw(st.sampled_from(scalars))
    raw[name] = value
    assert reason_of(_packed(raw), type(msg)) == "out_of_range"


@FUZZ
@given(msg=st.one_of(status_columns(), command_columns()), value=_OUT_OF_RANGE, data=st.data())
def test_a_column_entry_out_of_range_is_rejected(msg: Message, value: float, data: st.DataObject) -> None:
    assume(msg.ev_id)
    if isinstance(msg, ChargeCommandColumns):
        columns = ["power_kw", "valid_until"]
    else:
        columns = ["energy_needed_kwh", "power_kw", "max_power_kw"]
        if not math.isnan(value):
            columns += ["soc", "energy_to_full_kwh"]  # NaN is null there; every other value here is out of range
    name = data.draw(st.sampled_from(columns))
    raw = _raw(msg)
    col = np.frombuffer(raw[name], dtype="<f8").copy()
    col[data.draw(st.integers(0, len(col) - 1))] = value
    raw[name] = f64_bytes(col)
    assert reason_of(_packed(raw), type(msg)) == "out_of_range"


@FUZZ
@given(msg=any_message, value=st.sampled_from([-1, 2**63, 2**64 - 1]))
def test_a_sequence_number_beyond_int64_or_negative_is_rejected(msg: Message, value: int) -> None:
    assert reason_of(_packed(_raw(msg) | {"seq": value}), type(msg)) == "out_of_range"


@FUZZ
@given(msg=ev_statuses(), data=st.data())
def test_a_plugged_ev_with_a_past_or_unknown_departure_or_energy_to_full_is_accepted(
        msg: EVStatus, data: st.DataObject) -> None:
    """Drivers who stay on and stations that cannot tell are reality, not errors (docs/design.md §9.2, §9.4)."""
    raw = _raw(msg) | {"plugged": True, "energy_needed_kwh": 0.0}
    assert reason_of(_packed(raw | {"departure": None, "energy_to_full_kwh": None}), EVStatus) is None
    assume(msg.time > 0)
    past = data.draw(st.floats(min_value=0, max_value=msg.time, exclude_max=True))
    assert reason_of(_packed(raw | {"departure": past}), EVStatus) is None
    over = {"energy_needed_kwh": 2.0, "energy_to_full_kwh": 1.0}
    assert reason_of(_packed(raw | over), EVStatus) == "inconsistent"


@FUZZ
@given(msg=charge_commands(), data=st.data())
def test_an_expired_command_is_rejected(msg: ChargeCommand, data: st.DataObject) -> None:
    assume(msg.time > 0)
    until = data.draw(st.floats(min_value=0, max_value=msg.time, exclude_max=True))
    assert reason_of(_packed(_raw(msg) | {"valid_until": until}), ChargeCommand) == "expired"


@FUZZ
@given(msg=command_columns(), data=st.data())
def test_an_expired_command_in_columns_is_rejected(msg: ChargeCommandColumns, data: st.DataObject) -> None:
    assume(msg.ev_id and msg.time > 0)
    until = msg.column("valid_until").copy()
    until[data.draw(st.integers(0, len(until) - 1))] = data.draw(
        st.floats(min_value=0, max_value=msg.time, exclude_max=True))
    assert reason_of(_packed(_raw(msg) | {"valid_until": f64_bytes(until)}), ChargeCommandColumns) == "expired"


@FUZZ
@given(msg=status_columns(), data=st.data())
def test_columns_check_a_plugged_ev_like_the_per_ev_model(msg: EVStatusColumns, data: st.DataObject) -> None:
    """Making one EV of a valid columnar batch plugged without a departure or with a past one is accepted,
    and one that needs more than fits is rejected with the per-EV reason (the vectorised check agrees
    with `EVStatus`)."""
    assume(msg.ev_id)
    i = data.draw(st.integers(0, len(msg.ev_id) - 1))
    raw = _raw(msg)
    plugged = np.frombuffer(raw["plugged"], dtype=np.uint8).copy()
    plugged[i] = 1
    needed = msg.column("energy_needed_kwh").copy()
    needed[i] = 0.0
    raw |= {"plugged": u8_bytes(plugged), "energy_needed_kwh": f64_bytes(needed)}
    dep = msg.column("departure").copy()
    dep[i] = math.nan
    assert reason_of(_packed(raw | {"departure": f64_bytes(dep)}), EVStatusColumns) is None
    dep[i] = data.draw(st.floats(min_value=0, max_value=max(msg.time, 0.0)))
    assert reason_of(_packed(raw | {"departure": f64_bytes(dep)}), EVStatusColumns) is None
    to_full = msg.column("energy_to_full_kwh").copy()
    needed[i], to_full[i] = 2.0, 1.0
    over = {"energy_needed_kwh": f64_bytes(needed), "energy_to_full_kwh": f64_bytes(to_full)}
    assert reason_of(_packed(raw | over), EVStatusColumns) == "inconsistent"


@FUZZ
@given(msg=st.one_of(status_batches(), command_batches(), status_columns(), command_columns()), data=st.data())
def test_an_ev_twice_in_a_batch_is_rejected(msg: Message, data: st.DataObject) -> None:
    raw = _raw(msg)
    if isinstance(msg, EVStatusBatch | ChargeCommandBatch):
        items = raw["statuses" if isinstance(msg, EVStatusBatch) else "commands"]
        assume(items)
        items.insert(data.draw(st.integers(0, len(items))), data.draw(st.sampled_from(items)))
    else:
        evs = raw["ev_id"]
        assume(len(evs) >= 2)
        i, j = data.draw(st.lists(st.integers(0, len(evs) - 1), min_size=2, max_size=2, unique=True))
        evs[j] = evs[i]
    assert reason_of(_packed(raw), type(msg)) == "duplicate_id"


@FUZZ
@given(msg=any_message, data=st.data())
def test_truncated_bytes_are_not_msgpack(msg: Message, data: st.DataObject) -> None:
    wire = encode(msg)
    cut = data.draw(st.integers(0, len(wire) - 1))
    assert reason_of(wire[:cut], type(msg)) == "not_msgpack"


@FUZZ
@given(msg=any_message, data=st.data())
def test_a_flipped_byte_decodes_or_is_rejected(msg: Message, data: st.DataObject) -> None:
    wire = bytearray(encode(msg))
    i = data.draw(st.integers(0, len(wire) - 1))
    wire[i] ^= data.draw(st.integers(1, 255))
    decodes_or_rejects(bytes(wire), type(msg))


# -- (e) columnar lengths ----------------------------------------------------------------------------


@FUZZ
@given(msg=st.one_of(status_columns(), command_columns()), data=st.data())
def test_columns_of_the_wrong_length_are_rejected(msg: Message, data: st.DataObject) -> None:
    raw = _raw(msg)
    columns = [n for n, f in type(msg).model_fields.items() if f.annotation in (bytes, "bytes")]
    name = data.draw(st.sampled_from(columns))
    size = len(raw[name])
    wrong = data.draw(st.integers(0, size + 24).filter(lambda k: k != size))
    raw[name] = data.draw(st.binary(min_size=wrong, max_size=wrong))
    assert reason_of(_packed(raw), type(msg)) == "column_length"


@FUZZ
@given(msg=status_columns(), extra=ids)
def test_id_lists_of_the_wrong_length_are_rejected(msg: EVStatusColumns, extra: str) -> None:
    raw = _raw(msg)
    assume(extra not in raw["ev_id"])
    for ev_id, station_id in ([*raw["ev_id"], extra], raw["station_id"]), (raw["ev_id"], [*raw["station_id"], extra]):
        assert reason_of(_packed(raw | {"ev_id": ev_id, "station_id": station_id}), EVStatusColumns) == "column_length"


@pytest.mark.parametrize("model", [EVStatusColumns, ChargeCommandColumns])
def test_columnar_fields_are_found(model: type[Message]) -> None:
    """Guards the length test above: it finds the bin columns by their annotation."""
    columns = [n for n, f in model.model_fields.items() if f.annotation in (bytes, "bytes")]
    assert len(columns) == (7 if model is EVStatusColumns else 3)
