"""`evfleet monitor --site '*'` (issue 16 part 6): every site's power against its reference, and the portfolio's."""

from __future__ import annotations

import io
import threading
import time

from rich.console import Console

from common.model.config import Config
from common.wire.bus import BusConfig, Keys, free_port, open_session, router_config
from common.wire.messages import Telemetry, encode
from services.monitor import ALL_SITES, run_monitor

ZONE = Config().time.calendar().zone
T0 = Config().time.calendar().epoch_s


def _tel(seq: int, fleet: float, ref: float, headroom: float | None = None) -> Telemetry:
    return Telemetry(seq=seq, time=T0 + 600 * seq, step=seq, day=0, state={}, action=1, n_min=0, n_max=2,
                     fleet_kw=fleet, reference_kw=ref, reward=-(ref - fleet) ** 2, forced=0, n_plugged=2,
                     n_charging=1, policy="greedy", headroom_kw=headroom, max_kw=None if headroom is None else 50.0)


def test_the_portfolio_view_shows_each_site_and_the_total():
    ep = f"tcp/127.0.0.1:{free_port()}"
    buf = io.StringIO()
    ready = threading.Event()
    result: list[int] = []
    bus = BusConfig(site="portfolio", connect=(ep,))
    with open_session(router_config(ep)), open_session(BusConfig(site="x", connect=(ep,))) as z:
        worker = threading.Thread(target=lambda: result.append(run_monitor(
            bus, ZONE, count=3, idle_timeout_s=20, console=Console(file=buf, width=400), site=ALL_SITES,
            on_ready=lambda _: ready.set())), daemon=True)
        worker.start()
        assert ready.wait(20)
        time.sleep(0.5)  # its subscription reaches the router
        for key, msg in [(Keys("north").telemetry, _tel(1, 20.0, 25.0)),
                         (Keys("south").telemetry, _tel(1, 12.0, 10.0, headroom=38.0)),
                         (Keys("north").telemetry, _tel(2, 24.0, 25.0)),
                         (Keys("elsewhere").reference, b"not telemetry")]:
            z.put(key, encode(msg) if not isinstance(msg, bytes) else msg)
            time.sleep(0.2)
        worker.join(20)
    assert result == [3]
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("north ") and "fleet    20.0 kW" in lines[0]
    assert "portfolio of 1: fleet     20.0 kW  ref     25.0 kW  error     -5.0 kW" in lines[1]
    assert lines[2].startswith("south ") and "portfolio of 2: fleet     32.0 kW  ref     35.0 kW" in lines[3]
    assert "headroom    38.0 kW" in lines[3]
    assert "portfolio of 2: fleet     36.0 kW  ref     35.0 kW  error     +1.0 kW" in lines[5]
