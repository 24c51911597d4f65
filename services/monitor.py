"""`evfleet monitor`: a live terminal view of the aggregator's telemetry."""

from __future__ import annotations

import contextlib
import queue
from collections.abc import Callable
from datetime import datetime
from zoneinfo import ZoneInfo

from rich.console import Console

from common.wire.bus import BusConfig, BusTimeoutError, Inbox, Keys, open_session, subscribe
from common.wire.messages import Telemetry


def format_line(t: Telemetry, zone: ZoneInfo) -> str:
    when = datetime.fromtimestamp(t.time, zone).strftime("%m-%d %H:%M")
    signal_kw = t.reference_kw if t.reference_kw is not None else (t.pv_kw or 0.0)
    name = "ref" if t.reference_kw is not None else "PV "
    # Two bars on one scale: the fleet (█) against the reference or PV (│ marks its end).
    scale = 30.0 / max(1.0, signal_kw, t.fleet_kw)
    bar = list("█" * round(t.fleet_kw * scale) + " " * 31)[:31]
    bar[min(30, round(signal_kw * scale))] = "│"
    rejected = f"  rejected {sum(t.rejected.values())}" if t.rejected else ""
    return (f"{when} d{t.day:<3} fleet {t.fleet_kw:7.1f} kW  {name} {signal_kw:7.1f} kW  "
            f"H [{t.n_min:>4},{t.n_max:>4}] a {t.action:>4} forced {t.forced:>3}  r {t.reward:>11.2f}  "
            f"{''.join(bar)} {t.policy}{rejected}")


def run_monitor(bus: BusConfig, zone: ZoneInfo, count: int | None = None, idle_timeout_s: float | None = None,
                console: Console | None = None, on_ready: Callable[[str], None] | None = None) -> int:
    """Print one line per telemetry message; stop after `count` or `idle_timeout_s` of silence.

    `on_ready(text)` is told, once subscribed, what the monitor waits for (key and endpoints). No
    router within `bus.connect_timeout_ms` (when not -1) raises `BusTimeoutError` saying so.
    """
    console = console or Console()
    inbox = Inbox("monitor")
    n = 0
    key = Keys(bus.site).telemetry
    where = ", ".join(bus.connect) or "the --zenoh-config endpoints"
    with contextlib.ExitStack() as stack:
        try:
            session = stack.enter_context(open_session(bus))
        except BusTimeoutError as exc:
            if "Timeout" not in str(exc):
                raise
            raise BusTimeoutError(f"monitor: no router answered at {where} within "
                                  f"{bus.connect_timeout_ms / 1000:g} s") from None
        sub = subscribe(session, key, inbox, Telemetry, "tel")
        if on_ready is not None:
            on_ready(f"waiting for telemetry on {key} via {where}")
        try:
            while count is None or n < count:
                try:
                    _, _, t = inbox.get(timeout=idle_timeout_s)
                except queue.Empty:
                    break
                n += 1
                inbox.new_window()  # one telemetry per step: the flood cap counts per message here
                console.print(format_line(t, zone), highlight=False, markup=False, soft_wrap=True)
        finally:
            sub.undeclare()
    return n
