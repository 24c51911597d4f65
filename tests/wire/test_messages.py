from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest
from pydantic import ValidationError

from common.wire.columns import ChargeCommandColumns, EVStatusColumns, f64_bytes, u8_bytes
from common.wire.messages import (
    MAX_BATCH,
    MAX_ENTRIES,
    MAX_EV_KW,
    MAX_TEXT,
    REASONS,
    ChargeCommand,
    ChargeCommandBatch,
    EVStatus,
    EVStatusBatch,
    MessageError,
    PVSample,
    ReferenceSchedule,
    Telemetry,
    Tick,
    _reason,
    decode,
    encode,
    pack,
    valid_id,
)
from common.wire.schema import MESSAGE_TYPES, json_schemas, write_schemas

STATUS = dict(seq=3, time=1585724400.0, ev_id="ev-00001", station_id="home-ev-00001", plugged=True,
              departure=1585751400.0, energy_needed_kwh=2.5, energy_to_full_kwh=4.0, power_kw=5.0,
              max_power_kw=5.0, soc=0.76)

SAMPLES = [
    EVStatus(**STATUS),
    PVSample(seq=1, time=0.0, feed_id="site", power_kw=12.5, interval_s=600, weather_class=3, observed_class=2),
    ChargeCommand(seq=2, time=0.0, ev_id="ev-1", power_kw=5.0, forced=True, valid_until=1500.0),
    Tick(seq=4, time=0.0, step=7, departures=2, deadline_misses=0, shortfall_kwh=0.0, statuses=100),
    Telemetry(seq=5, time=0.0, step=1, day=0, state={"t": 0.0}, action=3, n_min=1, n_max=9, fleet_kw=15.0,
              reference_kw=20.0, reward=-25.0, forced=1, n_plugged=9, n_charging=3, policy="greedy",
              rejected={"not_msgpack": 1}),
    EVStatusBatch(seq=6, time=0.0, gateway_id="sim", statuses=[EVStatus(**STATUS)]),
    ReferenceSchedule(seq=7, time=0.0, start=1585724400.0, step_s=900.0, values_kw=[40.6, 40.6, 0.0]),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: m.kind)
def test_round_trip(msg):
    assert decode(encode(msg), type(msg)) == msg


def test_wire_is_a_plain_msgpack_map_with_version():
    raw = msgpack.unpackb(encode(SAMPLES[0]))
    assert raw["v"] == 1 and raw["ev_id"] == "ev-00001" and raw["soc"] == 0.76


# The bytes of three messages as the code before the split of messages.py encoded them. A round trip cannot see a
# change that both sides share (big-endian columns, a reordered field): a gateway in another language would.
PINNED = {
    "EVStatus": "8fa17601a373657107a474696d65cb41d954fc40000000a565765f6964a465762d31aa73746174696f6e5f6964a463732d31"
                "a7706c7567676564c3a9646570617274757265cb41d954ffc4000000b1656e657267795f6e65656465645f6b7768cb4025"
                "000000000000b2656e657267795f746f5f66756c6c5f6b7768cb4034000000000000a8706f7765725f6b77cb401d999999"
                "99999aac6d61785f706f7765725f6b77cb4026000000000000ac6d696e5f706f7765725f6b77cb0000000000000000aa6d"
                "6f64756c6174696e67c2a3736f63c0a96472697665725f6964c0",  # + driver_id: nil
    "EVStatusColumns": "de0012a17601a373657108a474696d65cb41d954fc40000000aa676174657761795f6964a26777a565765f6964"
                       "92a161a162aa73746174696f6e5f696492a27331a27332a7706c7567676564c4020100a9646570617274757265"
                       "c4100000004ffc54d941000000000000f87fb1656e657267795f6e65656465645f6b7768c410000000000000f83f"
                       "0000000000000000b2656e657267795f746f5f66756c6c5f6b7768c4100000000000000040000000000000f87f"
                       "a8706f7765725f6b77c4109a99999999990d400000000000000000ac6d61785f706f7765725f6b77c41000000000"
                       "000026409a99999999991d40a3736f63c410000000000000e03f000000000000f87fac6d696e5f706f7765725f6b"
                       "77c0aa6d6f64756c6174696e67c0ad6e6f745f666f6c6c6f77696e67c0ab6e6f745f64726177696e67c0"
                       "a96472697665725f6964c0",
    "ChargeCommandColumns": "88a17601a373657109a474696d65cb41d954fc40000000aa676174657761795f6964a26777a565765f6964"
                            "92a161a162a8706f7765725f6b77c41000000000000026400000000000000000a6666f72636564c402000"
                            "1ab76616c69645f756e74696cc4100000006cfd54d9410000006cfd54d941",
}


def test_the_wire_bytes_are_pinned():
    t = 1.7e9
    status = EVStatus(seq=7, time=t, ev_id="ev-1", station_id="cs-1", plugged=True, departure=t + 3600,
                      energy_needed_kwh=10.5, energy_to_full_kwh=20.0, power_kw=7.4, max_power_kw=11.0)
    cols = EVStatusColumns(
        seq=8, time=t, gateway_id="gw", ev_id=["a", "b"], station_id=["s1", "s2"], plugged=u8_bytes(np.array([1, 0])),
        departure=f64_bytes(np.array([t + 60, np.nan])), energy_needed_kwh=f64_bytes(np.array([1.5, 0.0])),
        energy_to_full_kwh=f64_bytes(np.array([2.0, np.nan])), power_kw=f64_bytes(np.array([3.7, 0.0])),
        max_power_kw=f64_bytes(np.array([11.0, 7.4])), soc=f64_bytes(np.array([0.5, np.nan])))
    cmds = ChargeCommandColumns(seq=9, time=t, gateway_id="gw", ev_id=["a", "b"],
                                power_kw=f64_bytes(np.array([11.0, 0.0])), forced=u8_bytes(np.array([0, 1])),
                                valid_until=f64_bytes(np.array([t + 1200, t + 1200])))
    for msg in (status, cols, cmds):
        assert encode(msg).hex() == PINNED[type(msg).__name__], type(msg).__name__


def test_pack_hot_path_decodes_like_encode():
    assert decode(pack({"v": 1, **STATUS}), EVStatus) == SAMPLES[0]


BAD_STATUSES = [
    # (what the bytes are, the reason): one example per reason of a per-EV status
    (b"\xc1", "not_msgpack"),
    (b"\x81\xa1v", "not_msgpack"),  # truncated: a map of one entry whose value is missing
    (msgpack.packb({1: 2}), "not_msgpack"),  # a key that is not a string
    (msgpack.packb([1, 2]), "not_a_map"),
    (msgpack.packb({"v": 2, **STATUS}), "version"),
    (msgpack.packb({**STATUS}), "version"),
    (msgpack.packb({"v": True, **STATUS}), "version"),
    (msgpack.packb({"v": 1.0, **STATUS}), "version"),
    (msgpack.packb({"v": 1, **STATUS, "extra": 1}), "unknown_field"),
    (msgpack.packb({"v": 1, **{k: x for k, x in STATUS.items() if k != "max_power_kw"}}), "missing_field"),
    (msgpack.packb({"v": 1, **STATUS, "plugged": 1}), "wrong_type"),
    (msgpack.packb({"v": 1, **STATUS, "seq": "3"}), "wrong_type"),
    (msgpack.packb({"v": 1, **STATUS, "seq": 3.0}), "wrong_type"),
    (msgpack.packb({"v": 1, **STATUS, "power_kw": "5"}), "wrong_type"),
    (msgpack.packb({"v": 1, **STATUS, "ev_id": b"ev-1"}, use_bin_type=True), "wrong_type"),
    (msgpack.packb({"v": 1, **STATUS, "energy_needed_kwh": -1}), "out_of_range"),
    (msgpack.packb({"v": 1, **STATUS, "power_kw": float("nan")}), "out_of_range"),
    (msgpack.packb({"v": 1, **STATUS, "power_kw": -0.5}), "out_of_range"),
    (msgpack.packb({"v": 1, **STATUS, "max_power_kw": 1e5}), "out_of_range"),
    (msgpack.packb({"v": 1, **STATUS, "soc": 1.5}), "out_of_range"),
    (msgpack.packb({"v": 1, **STATUS, "soc": -0.1}), "out_of_range"),
    (msgpack.packb({"v": 1, **STATUS, "time": -1.0}), "out_of_range"),
    (msgpack.packb({"v": 1, **STATUS, "time": float("inf")}), "out_of_range"),
    (msgpack.packb({"v": 1, **STATUS, "seq": -1}), "out_of_range"),
    (msgpack.packb({"v": 1, **STATUS, "seq": 2**63}), "out_of_range"),  # beyond int64
    (msgpack.packb({"v": 1, **STATUS, "departure": 1e12}), "out_of_range"),
    (msgpack.packb({"v": 1, **STATUS, "ev_id": "a/b"}), "invalid_id"),
    (msgpack.packb({"v": 1, **STATUS, "station_id": "st*"}), "invalid_id"),
    (msgpack.packb({"v": 1, **STATUS, "ev_id": "x" * 129}), "invalid_id"),
    (msgpack.packb({"v": 1, **{k: x for k, x in STATUS.items() if k != "energy_to_full_kwh"}}), "missing_field"),
    (msgpack.packb({"v": 1, **STATUS, "energy_needed_kwh": 4.5}), "inconsistent"),
    (msgpack.packb({"v": 1, **STATUS, "min_power_kw": 6.0}), "inconsistent"),  # above max_power_kw
    (msgpack.packb({"v": 1, **STATUS, "modulating": 1}), "wrong_type"),
    (msgpack.packb({"v": 1, **STATUS, "ev_id": b"\xff"}, use_bin_type=False), "not_msgpack"),  # str, not UTF-8
]


@pytest.mark.parametrize(("data", "reason"), BAD_STATUSES)
def test_bad_bytes_raise_one_error_type_with_a_reason(data, reason):
    with pytest.raises(MessageError) as info:
        decode(data, EVStatus)
    assert info.value.reason == reason
    assert info.value.reason in REASONS
    assert str(info.value)


@pytest.mark.parametrize(("over", "field"), [
    ({"energy_needed_kwh": -1}, "energy_needed_kwh"),
    ({"ev_id": "a/b"}, "ev_id"),
    ({"extra": 1}, "extra"),
    ({"min_power_kw": 6.0}, "min_power_kw"),
    ({"energy_needed_kwh": 4.5}, "energy_needed_kwh"),
])
def test_the_message_names_the_field(over, field):
    with pytest.raises(MessageError, match=field):
        decode(msgpack.packb({"v": 1, **STATUS, **over}), EVStatus)


def test_edge_values_are_accepted():
    """What is legal at the boundary: a departure at the status's own instant or past (a driver staying on),
    none declared, an energy to full not known, an unplugged EV without a departure (or with a stale one),
    a need equal to the energy to full (plus float noise), integers for numbers, a modulating station."""
    t = STATUS["time"]
    ok = [
        {"departure": t},
        {"departure": t - 3600},
        {"departure": None},
        {"energy_to_full_kwh": None, "energy_needed_kwh": 50.0},
        {"min_power_kw": 4.1, "modulating": True},
        {"plugged": False, "departure": None, "soc": None},
        {"plugged": False, "departure": t - 3600},  # the unplugged EV's old departure is ignored, not checked
        {"plugged": False, "energy_needed_kwh": 5.0, "energy_to_full_kwh": 0.0},  # ignored while unplugged
        {"energy_needed_kwh": 4.0 + 1e-9},
        {"time": 1585724400, "departure": 1585751400, "power_kw": 5, "soc": 1},  # msgpack ints for numbers
        {"seq": 2**63 - 1, "time": 0.0},
        {"max_power_kw": MAX_EV_KW, "power_kw": 0.0},
    ]
    for over in ok:
        msg = decode(msgpack.packb({"v": 1, **STATUS, **over}), EVStatus)
        assert isinstance(msg, EVStatus)


def test_models_check_what_decode_checks():
    """The constructors run the same semantic checks (a service building a bad message fails at once)."""
    with pytest.raises(ValidationError, match="inconsistent"):
        EVStatus(**(STATUS | {"energy_needed_kwh": 9.0}))
    with pytest.raises(ValidationError, match="expired"):
        ChargeCommand(seq=0, time=100.0, ev_id="ev-1", power_kw=5.0, forced=False, valid_until=99.0)


CMD = dict(v=1, seq=2, time=1000.0, ev_id="ev-1", power_kw=5.0, forced=True, valid_until=1500.0)


@pytest.mark.parametrize(("over", "reason"), [
    ({"valid_until": 999.0}, "expired"),
    ({"valid_until": float("inf")}, "out_of_range"),
    ({"power_kw": -1.0}, "out_of_range"),
    ({"forced": "no"}, "wrong_type"),
])
def test_bad_commands(over, reason):
    with pytest.raises(MessageError) as info:
        decode(msgpack.packb(CMD | over), ChargeCommand)
    assert info.value.reason == reason
    assert decode(msgpack.packb(CMD | {"valid_until": CMD["time"]}), ChargeCommand).valid_until == 1000.0


def test_batches_reject_duplicates_and_check_their_items():
    item = {"v": 1, **STATUS}
    batch = {"v": 1, "seq": 1, "time": 0.0, "gateway_id": "gw"}
    cases = [
        (batch | {"statuses": [item, item]}, "duplicate_id"),
        (batch | {"statuses": [item, item | {"ev_id": "ev-2", "energy_needed_kwh": 9.0}]}, "inconsistent"),
        (batch | {"statuses": [item | {"v": 2}]}, "version"),
        (batch | {"statuses": item}, "wrong_type"),
    ]
    for fields, reason in cases:
        with pytest.raises(MessageError) as info:
            decode(pack(fields), EVStatusBatch)
        assert info.value.reason == reason, fields
    with pytest.raises(MessageError, match=r"statuses\.1: min_power_kw: 9") as info:
        decode(pack(batch | {"statuses": [item, item | {"ev_id": "ev-2", "min_power_kw": 9.0}]}), EVStatusBatch)
    assert info.value.reason == "inconsistent"
    cmd = {"v": 1, "seq": 1, "time": 0.0, "gateway_id": "gw", "commands": [CMD, CMD]}
    with pytest.raises(MessageError) as info:
        decode(pack(cmd), ChargeCommandBatch)
    assert info.value.reason == "duplicate_id"


def test_size_caps():
    ids = ["a"] * (MAX_BATCH + 1)  # rejected for its length before the ids are looked at
    with pytest.raises(MessageError) as info:
        decode(pack(_columns(0) | {"ev_id": ids}), EVStatusColumns)
    assert info.value.reason == "too_large"
    tel = encode(SAMPLES[4])
    for over in ({"policy": "p" * (MAX_TEXT + 1)}, {"state": {f"f{i}": 0.0 for i in range(MAX_ENTRIES + 1)}},
                 {"flags": {"pv": "x" * (MAX_TEXT + 1)}}):
        with pytest.raises(MessageError) as info:
            decode(pack(msgpack.unpackb(tel) | over), Telemetry)
        assert info.value.reason == "too_large", over


def test_every_reason_is_documented_and_reached():
    """`REASONS` is the list telemetry counts by: each has a meaning and an example in this file."""
    elsewhere = {"column_length", "duplicate_id", "expired", "too_large"}  # the batch and command tests
    fallback = {"invalid_value"}  # pydantic error types we do not map (none is reachable today)
    assert {r for _, r in BAD_STATUSES} | elsewhere | fallback == set(REASONS)
    assert all(REASONS.values())
    assert _reason("some_future_pydantic_error") == "invalid_value"
    assert _reason("json_type") == "wrong_type" and _reason("float_parsing") == "wrong_type"


def test_valid_id():
    assert valid_id("ev-00001") and valid_id("a:b@c+d=e_f.g")
    assert not valid_id("a/b") and not valid_id("") and not valid_id("ev\n") and not valid_id("x" * 129)


def test_schema_export(tmp_path):
    paths = write_schemas(tmp_path)
    assert len(paths) == len(MESSAGE_TYPES)
    schema = json.loads((tmp_path / "ev_status.schema.json").read_text())
    assert schema["additionalProperties"] is False
    for name in ("v", "seq", "time", "ev_id", "station_id", "plugged", "departure", "energy_needed_kwh",
                 "energy_to_full_kwh", "power_kw", "max_power_kw", "soc"):
        assert name in schema["properties"]
    assert set(json_schemas()) == {m.kind for m in MESSAGE_TYPES}


def _columns(n: int = 3, **over) -> dict:
    ids = [f"ev-{i}" for i in range(n)]
    nan = float("nan")
    fields = {"v": 1, "seq": 1, "time": 10.0, "gateway_id": "gw", "ev_id": ids, "station_id": [f"s-{e}" for e in ids],
              "plugged": u8_bytes(np.arange(n) % 2 == 0), "departure": f64_bytes([100.0, nan, 300.0][:n]),
              "energy_needed_kwh": f64_bytes(np.ones(n)), "energy_to_full_kwh": f64_bytes(np.full(n, 2.0)),
              "power_kw": f64_bytes(np.zeros(n)), "max_power_kw": f64_bytes(np.full(n, 5.0)),
              "soc": f64_bytes([0.5, nan, 1.0][:n])}
    return fields | over


def test_columnar_status_round_trip_and_columns():
    msg = decode(pack(_columns()), EVStatusColumns)
    assert msg.column("plugged").tolist() == [True, False, True]
    assert msg.column("departure")[0] == 100.0 and np.isnan(msg.column("departure")[1])
    assert msg.column("max_power_kw").tolist() == [5.0] * 3
    raw = msgpack.unpackb(pack(_columns()))
    assert isinstance(raw["power_kw"], bytes) and len(raw["power_kw"]) == 3 * 8  # msgpack bin of <f8


@pytest.mark.parametrize(("over", "reason"), [
    ({"power_kw": f64_bytes([1.0, 2.0])}, "column_length"),
    ({"plugged": bytes([1, 0])}, "column_length"),
    ({"station_id": ["a", "b"]}, "column_length"),  # ids and columns disagree
    ({"ev_id": ["a", "b", "a"]}, "duplicate_id"),
    ({"energy_needed_kwh": f64_bytes([1.0, -1.0, 0.0])}, "out_of_range"),  # negative
    ({"max_power_kw": f64_bytes([1.0, float("nan"), 0.0])}, "out_of_range"),  # NaN where null is not allowed
    ({"power_kw": f64_bytes([0.0, 0.0, 2e4])}, "out_of_range"),  # beyond MAX_EV_KW
    ({"soc": f64_bytes([0.5, 1.5, 0.0])}, "out_of_range"),
    ({"soc": f64_bytes([0.5, float("-inf"), 0.0])}, "out_of_range"),
    ({"departure": f64_bytes([100.0, float("inf"), 300.0])}, "out_of_range"),  # even unplugged: NaN is null, inf is not
    ({"departure": f64_bytes([100.0, -5.0, 300.0])}, "out_of_range"),
    ({"time": -10.0}, "out_of_range"),
    ({"plugged": bytes([0, 2, 1])}, "wrong_type"),  # not a boolean
    ({"plugged": "\x01\x00\x01"}, "wrong_type"),  # a str, not a bin
    ({"ev_id": ["a", "b/c", "d"]}, "invalid_id"),  # an id that is not a key chunk
    ({"energy_needed_kwh": f64_bytes([1.0, 1.0, 2.5])}, "inconsistent"),  # index 2 needs more than fits
    ({"min_power_kw": f64_bytes([0.0, 9.0, 0.0])}, "inconsistent"),  # above max_power_kw
    ({"min_power_kw": f64_bytes([0.0, 0.0])}, "column_length"),
    ({"modulating": bytes([0, 2, 1])}, "wrong_type"),
    ({"not_following": bytes([0, 2, 1])}, "wrong_type"),  # the closed loop's flags are booleans too
    ({"not_drawing": bytes([0, 1])}, "column_length"),
    ({"extra": 1}, "unknown_field"),
])
def test_columnar_status_is_validated_vectorised(over, reason):
    with pytest.raises(MessageError) as info:
        decode(pack(_columns(**over)), EVStatusColumns)
    assert info.value.reason == reason


def test_columnar_status_edge_values_and_named_entry():
    ok = decode(pack(_columns(departure=f64_bytes([10.0, 5.0, 300.0]))), EVStatusColumns)  # at `time`; unplugged stale
    assert ok.column("departure")[0] == 10.0
    assert ok.column("min_power_kw").tolist() == [0.0] * 3 and not ok.column("modulating").any()  # left out
    unknown = decode(pack(_columns(departure=f64_bytes([9.0, 5.0, float("nan")]),  # past; not declared
                                   energy_to_full_kwh=f64_bytes([float("nan"), 1.0, 3.0]))), EVStatusColumns)
    assert np.isnan(unknown.column("energy_to_full_kwh")[0])
    with pytest.raises(MessageError, match=r"energy_needed_kwh\[2\] \('ev-2'\)"):
        decode(pack(_columns(energy_needed_kwh=f64_bytes([1.0, 1.0, 2.5]))), EVStatusColumns)
    assert decode(pack(_columns(0)), EVStatusColumns).ev_id == []  # an empty batch is a batch
    assert not ok.column("not_following").any() and not ok.column("not_drawing").any()  # absent: nobody flagged
    flagged = decode(pack(_columns(not_following=u8_bytes([0, 0, 1]), not_drawing=u8_bytes([1, 0, 0]))),
                     EVStatusColumns)
    assert flagged.column("not_following").tolist() == [False, False, True]
    assert flagged.column("not_drawing").tolist() == [True, False, False]


def test_columnar_commands_and_shared_key_decoding():
    cmd = {"v": 1, "seq": 2, "time": 0.0, "gateway_id": "gw", "ev_id": ["a", "b"], "power_kw": f64_bytes([5.0, 0.0]),
           "forced": u8_bytes([True, False]), "valid_until": f64_bytes([1500.0, 1500.0])}
    both = (ChargeCommandBatch, ChargeCommandColumns)
    msg = decode(pack(cmd), both)
    assert isinstance(msg, ChargeCommandColumns) and msg.column("forced").tolist() == [True, False]
    batch = ChargeCommandBatch(seq=1, time=0.0, gateway_id="gw", commands=[SAMPLES[2]])
    assert decode(encode(batch), both) == batch  # the list batch on the same key still decodes
    bad = [({"valid_until": f64_bytes([float("inf"), 0.0])}, "out_of_range"),
           ({"valid_until": f64_bytes([0.0, 0.0]), "time": 1.0}, "expired"),
           ({"forced": u8_bytes([1, 0, 1])}, "column_length"),
           ({"ev_id": ["a", "a"]}, "duplicate_id"),
           ({"power_kw": f64_bytes([5.0, -1.0])}, "out_of_range")]
    for over, reason in bad:
        with pytest.raises(MessageError) as info:
            decode(pack(cmd | over), both)
        assert info.value.reason == reason, over
    status = decode(pack(_columns()), (EVStatusBatch, EVStatusColumns))
    assert isinstance(status, EVStatusColumns)


@pytest.mark.parametrize(("seed", "step_min", "control_min", "home_target"), [
    (1, 10, 20, 1.0), (2, 5, 20, 1.0), (3, 30, 60, 0.8), (4, 60, 120, 0.9),
])
def test_simulator_statuses_always_pass_the_checks(seed, step_min, control_min, home_target):
    """The simulator never sends what the codec rejects (the bus runs would stop equalling the in-process
    ones): every status of a few days, per EV and columnar, under random on/off commands, decodes, with
    step lengths from 5 to 60 min and a home target below full (energy needed < energy to full). A plugged
    EV's departure is at least one step after `time`: `advance_events` unplugs an EV at its departure
    minute before the statuses are built, and a stay lasts at least one step (`draw_day`)."""
    from common.model.config import Config
    from services.charger_sim.service import Stations

    data = Config(seed=seed).model_dump(mode="json")
    data["time"] |= {"sim_step_min": step_min, "control_step_min": control_min}
    data["commute"]["home_target_soc"] = home_target
    st = Stations(Config.model_validate(data).with_fleet_size(40))
    rng = np.random.default_rng(seed)
    seq = 0
    for _ in range(3 * st.config.time.steps_per_day):
        st.fleet.advance_events()
        fields = st.status_fields(seq)
        seq += len(fields)
        for f in fields:
            decode(pack(f), EVStatus)
        cols = decode(pack(st.status_columns(seq, "sim")), (EVStatusBatch, EVStatusColumns))
        seq += 1
        assert isinstance(cols, EVStatusColumns) and len(cols.ev_id) == st.n
        # Random commands, valid until the next step, so SOCs spread over the whole range.
        now = st.clock.epoch(st.fleet.now)
        st.cmd_on[:] = rng.random(st.n) < 0.5
        st.cmd_until[:] = now + step_min * 60.0 + 1.0
        st.charge()
    assert seq > 0


def _full_wire_maps() -> dict[str, dict]:
    """One valid message of every kind as the map on the wire, with every field (optional ones too)."""
    unplugged = {**STATUS, "plugged": False, "departure": None, "soc": None}
    command = dict(seq=2, time=0.0, ev_id="ev-1", power_kw=5.0, forced=True, valid_until=1500.0)
    messages = [
        EVStatus(**unplugged), SAMPLES[1], SAMPLES[2], SAMPLES[3], SAMPLES[4],
        EVStatusBatch(seq=6, time=0.0, gateway_id="gw", statuses=[EVStatus(**STATUS)]),
        ChargeCommandBatch(seq=7, time=0.0, gateway_id="gw", commands=[ChargeCommand(**command)]),
    ]
    maps = {m.kind: msgpack.unpackb(encode(m)) for m in messages}
    maps[EVStatusColumns.kind] = _columns() | {"min_power_kw": f64_bytes([0.0, 0.0, 1.4]),
                                               "modulating": u8_bytes([False, False, True])}
    maps[ReferenceSchedule.kind] = msgpack.unpackb(encode(SAMPLES[-1]))
    maps[ChargeCommandColumns.kind] = {"v": 1, "seq": 1, "time": 10.0, "gateway_id": "gw", "ev_id": ["a", "b"],
                                       "power_kw": f64_bytes([5.0, 0.0]), "forced": u8_bytes([True, False]),
                                       "valid_until": f64_bytes([20.0, 30.0])}
    return maps


@pytest.mark.parametrize("model", MESSAGE_TYPES, ids=lambda m: m.kind)
def test_the_schema_requires_v_as_the_decoder_does(model):
    """A gateway author reads the schema: what it requires is exactly enough for the decoder, `v` included."""
    schema = json_schemas()[model.kind]
    assert "v" in schema["required"]
    assert schema["properties"]["v"]["const"] == 1 and "default" not in schema["properties"]["v"]
    full = _full_wire_maps()[model.kind]
    assert set(schema["required"]) <= set(full)
    required_only = {k: full[k] for k in schema["required"]}
    assert decode(pack(required_only), model).v == 1  # the schema's required fields suffice
    without_v = {k: v for k, v in required_only.items() if k != "v"}
    with pytest.raises(MessageError) as info:  # and the one it now requires is required
        decode(pack(without_v), model)
    assert info.value.reason == "version"


@pytest.mark.parametrize(("over", "reason"), [
    ({"values_kw": []}, "invalid_value"),  # a schedule carries at least one value
    ({"values_kw": [1.0, -1.0]}, "out_of_range"),
    ({"values_kw": [1.0, float("nan")]}, "out_of_range"),
    ({"step_s": 0.0}, "out_of_range"),
    ({"step_s": 90_000.0}, "out_of_range"),  # more than a day per value
    ({"start": 1e11 - 100.0, "step_s": 60.0}, "out_of_range"),  # ends beyond the time bound
    ({"values_kw": "40"}, "wrong_type"),
])
def test_bad_reference_schedules(over, reason):
    good = msgpack.unpackb(encode(SAMPLES[-1]))
    with pytest.raises(MessageError) as info:
        decode(pack(good | over), ReferenceSchedule)
    assert info.value.reason == reason, over
