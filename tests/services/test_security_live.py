"""Issue 17 end to end: the live aggregator under the generated profile, as deployed.

The four commands of the issue, in one process: the profile's router, `run_live` with the
aggregator's credentials, `run_monitor` with the monitor's, and a third-party gateway that uses
zenoh's usual API — a declared publisher for its statuses, a wildcard subscription for its commands.
Before the fix the monitor printed nothing and the gateway's statuses were lost without an error.
"""

from __future__ import annotations

import io
import queue
import threading
import time
from zoneinfo import ZoneInfo

import msgpack
from rich.console import Console

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.wire.bus import free_port, open_session, publisher
from common.wire.messages import Telemetry, decode
from services.aggregator.live import LiveOptions, run_live
from services.monitor import run_monitor
from tests.services.test_security import B, client, generate, profile_router

PERIOD = 0.3


def _status(ev: str, seq: int) -> bytes:
    now = time.time()
    return msgpack.packb({
        "v": 1, "seq": seq, "time": now, "ev_id": ev, "station_id": "gw-1", "plugged": True,
        "departure": now + 8 * 3600, "energy_needed_kwh": 10.0, "energy_to_full_kwh": 12.0, "power_kw": 0.0,
        "max_power_kw": 5.0, "soc": None,
    })


def test_live_aggregator_under_the_profile_serves_a_monitor_and_a_declared_publisher_station(tmp_path, capsys):
    profile = generate(tmp_path, free_port())
    agg_bus, mon_bus = client(profile, "aggregator"), client(profile, "monitor")
    stop = threading.Event()
    result: dict = {}
    with open_session(profile_router(profile)), open_session(client(profile, "gw-1")) as gw, \
            open_session(client(profile, "monitor")) as watcher:
        cmds: queue.Queue[tuple[str, dict]] = queue.Queue()
        tel: queue.Queue[Telemetry] = queue.Queue()
        subs = [gw.declare_subscriber(f"{B}/cmd/**", lambda s: cmds.put(
                    (str(s.key_expr), msgpack.unpackb(s.payload.to_bytes())))),
                watcher.declare_subscriber(f"{B}/**", lambda s: tel.put(decode(s.payload.to_bytes(), Telemetry)))]
        token = gw.liveliness().declare_token(f"{B}/alive/station/gw-1")
        status = publisher(gw, f"{B}/ev/ev-3/status")
        opts = LiveOptions(period_s=PERIOD, stop=stop)
        agg = threading.Thread(target=lambda: result.setdefault("steps", run_live(
            Config(), agg_bus, Case.load, make_policy("greedy"), opts)), daemon=True)
        agg.start()
        try:
            assert status.wait_matching(10), "the gateway's publisher never heard of the aggregator"
            status.put(_status("ev-4", 0))  # its own key, another EV's status: the ACL cannot tell
            for seq in range(1, 6):
                status.put(_status("ev-3", seq))
                time.sleep(0.05)
            out = io.StringIO()
            n = run_monitor(mon_bus, ZoneInfo("America/Los_Angeles"), count=2, idle_timeout_s=15,
                            console=Console(file=out, width=200))
            assert n == 2 and len(out.getvalue().splitlines()) == 2  # `evfleet monitor` prints telemetry
            key, cmd = cmds.get(timeout=10)  # commands reach the gateway's wildcard subscription
            assert (key, cmd["ev_id"]) == (f"{B}/cmd/ev-3", "ev-3")
            t = tel.get(timeout=10)
            while t.n_plugged < 1:
                t = tel.get(timeout=10)  # the declared publisher's statuses reached the aggregator
            assert t.rejected == {"key_mismatch": 1}
            assert {k for k, _ in list(cmds.queue)} <= {f"{B}/cmd/ev-3"}
        finally:
            stop.set()
            agg.join(30)
            status.undeclare()
            token.undeclare()
            for s in subs:
                s.undeclare()
    assert result["steps"] >= 2
    # The rejection is logged, not only counted (reliability.md: at a bounded rate, with its source).
    err = capsys.readouterr().err
    assert f"aggregator: rejected 1 message(s) (key_mismatch); latest on {B}/ev/ev-3/status" in err, err
