"""`services.monitor.MonitorFeed` (shared by the terminal and the web monitor) on a real, in-process router:
what it receives and what it refuses."""

from __future__ import annotations

import contextlib
import queue
import time

from common.wire.bus import BusConfig, Keys, free_port, open_session
from common.wire.messages import ChargeCommand, Tick, encode
from services.monitor import Watch, open_feed
from tests.webmon.conftest import EPOCH, telemetry


def _drain(feed, n: int, timeout_s: float = 10.0) -> list:
    out, deadline = [], time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        with contextlib.suppress(queue.Empty):
            out.append(feed.get(timeout=0.2))
    return out


def test_the_feed_sees_telemetry_commands_and_ticks_and_judges_a_sparse_source_by_the_wall_clock() -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = Keys("f")
    with open_session(BusConfig(mode="router", connect=(), listen=(endpoint,))), \
            open_session(BusConfig(site="f", connect=(endpoint,))) as pub, \
            open_feed(BusConfig(site="f", connect=(endpoint,)), Watch.everything()) as feed:
        time.sleep(0.3)  # the subscriptions reach the router
        # An EV back after five hours away: its next command is that much later than its last one, while
        # the site's clock (the ticks, every step) moved on meanwhile.
        for k in range(31):
            t = EPOCH + 600.0 * k
            pub.put(keys.clock, encode(Tick(seq=k + 1, time=t, step=k)))
            if k in (0, 30):
                pub.put(keys.cmd("ev-1"), encode(ChargeCommand(seq=k + 1, time=t, ev_id="ev-1", power_kw=5.0,
                                                               forced=False, valid_until=t + 1500)))
        time.sleep(0.2)
        pub.put(keys.telemetry, encode(telemetry(30, 4.0, 5.0)))
        pub.put(keys.cmd("ev-2"), b"\x93garbage")
        ahead = time.time() + 3 * 3600.0  # hours ahead of the wall clock: refused
        pub.put(keys.cmd("ev-3"), encode(ChargeCommand(seq=1, time=ahead, ev_id="ev-3", power_kw=5.0, forced=False,
                                                       valid_until=ahead)))
        events = _drain(feed, 34)
        tags = [e.tag for e in events]
        assert tags.count("tick") == 31 and tags.count("telemetry") == 1
        cmds = [e.message for e in events if e.tag == "cmd"]
        assert [c.time for c in cmds] == [EPOCH, EPOCH + 18_000.0] and {e.key for e in events if e.tag == "cmd"} == {
            keys.cmd("ev-1")}
        assert all(e.at > 0 for e in events)
        time.sleep(0.2)
        assert feed.rejected == {"not_msgpack": 1, "future": 1}  # the garbage and ev-3, counted; nothing real
