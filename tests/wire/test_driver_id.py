"""`EVStatus.driver_id` on the wire: an id or null, the same through the model, the fast path, rows and columns;
old senders without it are taken (null), a bad one refused and counted with the reason of any bad field; and
`common.model.driver_ids.driver_key`, the drivers' ids as the wire names them."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from common.model.driver_ids import HASH_PREFIX, MAX_DRIVER_ID, driver_key
from common.wire import fast
from common.wire.bus import Inbox
from common.wire.columns import EVStatusColumns, f64_bytes, u8_bytes
from common.wire.messages import _ID_PATTERN, EVStatus, MessageError, decode, encode, valid_id

BASE = {"v": 1, "seq": 1, "time": 600.0, "ev_id": "ev-1", "station_id": "wb-1", "plugged": True, "departure": None,
        "energy_needed_kwh": 5.0, "energy_to_full_kwh": 9.0, "power_kw": 0.0, "max_power_kw": 11.0,
        "min_power_kw": 0.0, "modulating": False, "soc": None}
BAD = [("", "invalid_id"), ("d" * 129, "invalid_id"), ("a b", "invalid_id"), ("DE*ABC", "invalid_id"),
       (7, "wrong_type"), (["d-1"], "wrong_type"), (b"d-1", "wrong_type")]


def _bytes(**change: object) -> bytes:
    return msgpack.packb(BASE | change, use_bin_type=True)


@pytest.mark.parametrize("driver", ["000000428", "d" * 128, None])
def test_a_status_with_and_without_a_driver_round_trips_on_every_path(driver):
    data = _bytes(driver_id=driver)
    msg = decode(data, EVStatus)
    assert msg.driver_id == driver
    assert fast.status(data) == msg and fast.decode(data, EVStatus) == msg
    assert decode(encode(msg), EVStatus) == msg
    rows = fast.status_rows(["k0", "k1"], [data, _bytes(ev_id="ev-2", driver_id="x")])
    assert rows is not None and rows.driver_id == [driver, "x"]
    assert rows.take(np.array([True, False])).driver_id == [driver]


def test_an_old_sender_without_the_field_is_taken_as_not_known():
    data = msgpack.packb(BASE, use_bin_type=True)  # no driver_id key at all
    assert decode(data, EVStatus).driver_id is None
    assert fast.status(data).driver_id is None
    assert fast.status_rows(["k"], [data]).driver_id == [None]


@pytest.mark.parametrize("bad, reason", BAD)
def test_a_bad_driver_is_refused_with_its_reason_and_counted(bad, reason):
    data = _bytes(driver_id=bad)
    with pytest.raises(MessageError) as exc:
        decode(data, EVStatus)
    assert exc.value.reason == reason and "driver_id" in str(exc.value)
    assert fast.status(data) is None  # the fast path refuses it too, and the model explains
    assert fast.status_rows(["a", "b"], [_bytes(ev_id="ev-2"), data]) is None
    inbox = Inbox("test")
    assert inbox.admit("evfleet/s/ev/ev-1/status", data, EVStatus) is None
    assert inbox.admit("evfleet/s/ev/ev-2/status", _bytes(ev_id="ev-2", driver_id="ok"), EVStatus) is not None
    assert inbox.rejected.snapshot()[reason] == 1


def _columns(**extra: object) -> EVStatusColumns:
    n = 3
    return EVStatusColumns(seq=1, time=600.0, gateway_id="gw", ev_id=["a", "b", "c"], station_id=["s1", "s2", "s3"],
                           plugged=u8_bytes(np.ones(n)), departure=f64_bytes(np.full(n, np.nan)),
                           energy_needed_kwh=f64_bytes(np.ones(n)), energy_to_full_kwh=f64_bytes(np.full(n, 2.0)),
                           power_kw=f64_bytes(np.zeros(n)), max_power_kw=f64_bytes(np.full(n, 11.0)),
                           soc=f64_bytes(np.full(n, np.nan)), **extra)


def test_columns_carry_drivers_or_leave_them_out():
    cols = _columns(driver_id=["d-1", None, "d-3"])
    back = decode(encode(cols), EVStatusColumns)
    assert back.driver_id == ["d-1", None, "d-3"]
    assert decode(encode(_columns()), EVStatusColumns).driver_id is None
    for bad, reason in [(["d-1", None], "column_length"), (["d-1", "a b", None], "invalid_id"),
                        (["d-1", 3, None], "wrong_type")]:
        raw = msgpack.unpackb(encode(cols))
        raw["driver_id"] = bad
        with pytest.raises(MessageError) as exc:
            decode(msgpack.packb(raw, use_bin_type=True), EVStatusColumns)
        assert exc.value.reason == reason, bad


@pytest.mark.parametrize("text", ["000000428", "d" * MAX_DRIVER_ID, "d" * (MAX_DRIVER_ID + 1), "DE*ABC*C123456*7",
                                  "Jane Doe", "é", "x/y", "a\nb"])
def test_a_driver_key_is_a_wire_id_stable_and_itself_where_it_can_be(text):
    key = driver_key(text)
    assert valid_id(key)  # the module's alphabet is the wire's (common.wire.messages._ID_PATTERN)
    assert key == driver_key(text)
    assert (key == text) == (len(text) <= MAX_DRIVER_ID and bool(__import__("re").fullmatch(_ID_PATTERN, text)))
    assert driver_key(text.upper()) == key  # case-insensitive, as OCPP's id tokens are
    for limit in (20, 36):  # OCPP 1.6 idTag, 2.0.1 idToken
        short = driver_key(text, limit)
        assert len(short) <= limit and valid_id(short)
        assert short == (text if len(text) <= limit and key == text else HASH_PREFIX + short[len(HASH_PREFIX):])
    assert driver_key(None) is None and driver_key("") is None
    assert driver_key("a" * 40, 20) != driver_key("a" * 41, 20)  # never cut into another driver's
