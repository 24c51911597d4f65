from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest

from common.messages import (
    MESSAGE_TYPES,
    ChargeCommand,
    ChargeCommandBatch,
    ChargeCommandColumns,
    EVStatus,
    EVStatusBatch,
    EVStatusColumns,
    MessageError,
    PVSample,
    Telemetry,
    Tick,
    decode,
    encode,
    f64_bytes,
    json_schemas,
    pack,
    u8_bytes,
    write_schemas,
)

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
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: m.kind)
def test_round_trip(msg):
    assert decode(encode(msg), type(msg)) == msg


def test_wire_is_a_plain_msgpack_map_with_version():
    raw = msgpack.unpackb(encode(SAMPLES[0]))
    assert raw["v"] == 1 and raw["ev_id"] == "ev-00001" and raw["soc"] == 0.76


def test_pack_hot_path_decodes_like_encode():
    assert decode(pack({"v": 1, **STATUS}), EVStatus) == SAMPLES[0]


@pytest.mark.parametrize(("data", "reason"), [
    (b"\xc1", "not_msgpack"),
    (msgpack.packb([1, 2]), "not_a_map"),
    (msgpack.packb({"v": 2, **STATUS}), "version"),
    (msgpack.packb({**STATUS}), "version"),
    (msgpack.packb({"v": 1, **STATUS, "energy_needed_kwh": -1}), "invalid_ev_status"),
    (msgpack.packb({"v": 1, **STATUS, "ev_id": "a/b"}), "invalid_ev_status"),
    (msgpack.packb({"v": 1, **STATUS, "extra": 1}), "invalid_ev_status"),
    (msgpack.packb({"v": 1, **STATUS, "power_kw": float("nan")}), "invalid_ev_status"),
])
def test_bad_bytes_raise_one_error_type_with_a_reason(data, reason):
    with pytest.raises(MessageError) as info:
        decode(data, EVStatus)
    assert info.value.reason == reason
    assert str(info.value)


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


@pytest.mark.parametrize("over", [
    {"power_kw": f64_bytes([1.0, 2.0])},  # wrong length
    {"energy_needed_kwh": f64_bytes([1.0, -1.0, 0.0])},  # negative
    {"max_power_kw": f64_bytes([1.0, float("nan"), 0.0])},  # NaN where null is not allowed
    {"soc": f64_bytes([0.5, 1.5, 0.0])},  # out of range
    {"plugged": bytes([0, 2, 1])},  # not a boolean
    {"station_id": ["a", "b"]},  # ids and columns disagree
    {"ev_id": ["a", "b/c", "d"]},  # an id that is not a key chunk
])
def test_columnar_status_is_validated_vectorised(over):
    with pytest.raises(MessageError) as info:
        decode(pack(_columns(**over)), EVStatusColumns)
    assert info.value.reason == "invalid_ev_status_columns"


def test_columnar_commands_and_shared_key_decoding():
    cmd = {"v": 1, "seq": 2, "time": 0.0, "gateway_id": "gw", "ev_id": ["a", "b"], "power_kw": f64_bytes([5.0, 0.0]),
           "forced": u8_bytes([True, False]), "valid_until": f64_bytes([1500.0, 1500.0])}
    both = (ChargeCommandBatch, ChargeCommandColumns)
    msg = decode(pack(cmd), both)
    assert isinstance(msg, ChargeCommandColumns) and msg.column("forced").tolist() == [True, False]
    batch = ChargeCommandBatch(seq=1, time=0.0, gateway_id="gw", commands=[SAMPLES[2]])
    assert decode(encode(batch), both) == batch  # the list batch on the same key still decodes
    with pytest.raises(MessageError):
        decode(pack(cmd | {"valid_until": f64_bytes([float("inf"), 0.0])}), both)
    status = decode(pack(_columns()), (EVStatusBatch, EVStatusColumns))
    assert isinstance(status, EVStatusColumns)
