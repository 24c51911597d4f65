from __future__ import annotations

import queue
import time

import pytest

from common.wire.bus import (
    BusConfig,
    BusTimeoutError,
    Inbox,
    Keys,
    ev_id_of,
    free_port,
    open_session,
    put,
    router_config,
    subscribe,
    wait_alive,
)
from common.wire.messages import EVStatus, pack


def test_keys_follow_design():
    k = Keys("demo")
    assert k.status("ev-1") == "evfleet/demo/ev/ev-1/status"
    assert k.pv("roof") == "evfleet/demo/pv/roof"
    assert k.cmd("ev-1") == "evfleet/demo/cmd/ev-1"
    assert k.telemetry == "evfleet/demo/telemetry"
    assert k.clock == "evfleet/demo/clock"
    assert ev_id_of(k.status("ev-9")) == "ev-9" and ev_id_of(k.cmd("ev-9")) == "ev-9"


def test_config_defaults_are_explicit_loopback_without_multicast():
    b = BusConfig()
    assert b.connect == ("tcp/127.0.0.1:7447",) and not b.multicast_scouting
    conf = b.zenoh_config()
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("connect/timeout_ms") == "-1"


def test_config_rejects_bad_site():
    with pytest.raises(ValueError):
        BusConfig(site="a/b")


def test_pubsub_through_router_counts_rejections():
    ep = f"tcp/127.0.0.1:{free_port()}"
    client = BusConfig(connect=(ep,), site="t")
    keys = Keys("t")
    with open_session(router_config(ep)), open_session(client) as a, open_session(client) as b:
        inbox = Inbox()
        sub = subscribe(b, keys.all_status, inbox, EVStatus, "s")
        token = b.liveliness().declare_token(keys.alive("listener"))
        wait_alive(a, keys, ["listener"], timeout_s=20)
        n = 500
        for i in range(n):
            put(a, keys.status(f"ev-{i}"), pack({
                "v": 1, "seq": i, "time": 0.0, "ev_id": f"ev-{i}", "station_id": "s", "plugged": False,
                "energy_needed_kwh": 0.0, "energy_to_full_kwh": 0.0, "power_kw": 0.0, "max_power_kw": 5.0}))
        put(a, keys.status("junk"), b"not msgpack at all \xc1")
        got = [inbox.get(timeout=20)[2].seq for _ in range(n)]
        assert got == list(range(n))  # reliable, in order, nothing lost
        deadline = time.monotonic() + 20
        while not inbox.rejected and time.monotonic() < deadline:
            time.sleep(0.01)
        assert inbox.rejected == {"not_msgpack": 1}
        with pytest.raises(queue.Empty):
            inbox.get(timeout=0.05)
        token.undeclare()
        sub.undeclare()


def test_wait_alive_times_out_with_names():
    ep = f"tcp/127.0.0.1:{free_port()}"
    with (open_session(router_config(ep)), open_session(BusConfig(connect=(ep,), site="t")) as s,
          pytest.raises(BusTimeoutError, match="nobody")):
        wait_alive(s, Keys("t"), ["nobody"], timeout_s=0.3)
