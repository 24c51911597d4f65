from __future__ import annotations

import json

import msgpack
import pytest

from common.messages import (
    MESSAGE_TYPES,
    ChargeCommand,
    EVStatus,
    EVStatusBatch,
    MessageError,
    PVSample,
    Telemetry,
    Tick,
    decode,
    encode,
    json_schemas,
    pack,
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
