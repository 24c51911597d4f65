"""The gateway author's example (examples/minimal_gateway.py, plain zenoh + msgpack) against `evfleet aggregator
--live` with a purchased curve from a file: real processes, as a new gateway author would run them."""

from __future__ import annotations

import contextlib
import queue
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest

from tests.conftest import kill_all, plain_session, start_service

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SITE = "example"


def _wait(q: queue.Queue, until, timeout: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        with contextlib.suppress(queue.Empty):
            msg = q.get(timeout=left)
            if until(msg):
                return msg
    raise AssertionError("not seen in time")


def test_the_example_gateway_follows_the_purchased_curve_and_falls_back_to_full_power(tmp_path):
    from common.wire.bus import free_port, open_session, router_config

    curve = tmp_path / "curve.csv"
    curve.write_text("time,kW\n00:00,6.0\n12:00,6.0\n")  # a daily profile: 6 kW bought all day
    ep = f"tcp/127.0.0.1:{free_port()}"
    procs: list[subprocess.Popen] = []
    with open_session(router_config(ep)), plain_session(ep) as z:
        tel: queue.Queue = queue.Queue()
        status: queue.Queue = queue.Queue()
        z.declare_subscriber(f"evfleet/{SITE}/telemetry", lambda s: tel.put(msgpack.unpackb(s.payload.to_bytes())))
        z.declare_subscriber(f"evfleet/{SITE}/ev/ev-1/status",
                             lambda s: status.put(msgpack.unpackb(s.payload.to_bytes())))
        gw_log = tmp_path / "gateway.log"
        try:
            procs.append(subprocess.Popen(
                [sys.executable, str(ROOT / "examples" / "minimal_gateway.py"), "--connect", ep, "--site", SITE,
                 "--period", "0.3", "--seconds", "60"], stdout=gw_log.open("w"), stderr=subprocess.STDOUT,
                cwd=ROOT, start_new_session=True))
            _wait(status, lambda s: s["plugged"])
            agg = start_service("aggregator", "--live", "--case", "load", "--policy", "greedy", "--period", "0.5",
                                "--reference", str(curve), "--site", SITE, "--connect", ep,
                                log=tmp_path / "aggregator.log")
            procs.append(agg)
            # The modulating 11 kW wallbox is told 6 kW (between its 4.1 kW minimum and its max), and draws it.
            t = _wait(tel, lambda t: t["n_plugged"] == 1 and abs(t["fleet_kw"] - 6.0) < 1e-9)
            assert t["reference_kw"] == 6.0 and t["rejected"] == {} and "reference" not in t["flags"]
            assert "command 6.00 kW" in gw_log.read_text()
            agg.terminate()
            assert agg.wait(30) == 130  # SIGTERM: a clean stop
            # Its last command lapses (1.25 periods): the wallbox is back on its fail-safe, full power.
            _wait(status, lambda s: s["power_kw"] == 11.0, timeout=10)
        finally:
            kill_all(procs)
