"""`evfleet aggregator --live`: the control loop on the wall clock, for real stations.

No simulator tick: stations and gateways publish statuses whenever they like (per-EV `EVStatus`,
or `EVStatusBatch` / `EVStatusColumns` from a gateway); the loop keeps the latest of every EV and,
every control step of wall time (aligned to the wall clock: :00, :20, :40 by default), runs the
same `AggregatorCore.control_live` → `Controller` calls as lockstep, publishes a command to every
plugged EV (valid for a control step plus half a simulation step, scaled with the period) and the
telemetry. A station whose command expires charges at full power, so a lost aggregator never
strands a driver. The period is injectable (`--period`, tests) and so is the clock.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from common.bus import BusConfig, Inbox, Keys, open_session, subscribe
from common.config import Case, Config
from common.messages import EVStatus, EVStatusBatch, EVStatusColumns, PVSample
from common.policy import Policy
from services.aggregator.core import AggregatorCore
from services.aggregator.service import SERVICE, _publish, take_statuses


@dataclass
class LiveOptions:
    feed_id: str = "site"
    period_s: float | None = None  # control period, wall seconds (default: the config's control step)
    align: bool | None = None  # fire on multiples of the period of wall time (default: when the period is the config's)
    max_steps: int | None = None  # stop after this many control steps (tests); None: until stopped
    stop: threading.Event | None = None


def run_live(config: Config, bus: BusConfig, case: Case, policy: Policy, opts: LiveOptions,
             now: Callable[[], float] = time.time, on_step: Callable[[AggregatorCore], None] | None = None) -> int:
    """Control on the wall clock until stopped (Ctrl-C, `opts.stop`, `opts.max_steps`); return the steps run."""
    core = AggregatorCore(config, case, policy)
    control_s = config.time.control_step_min * 60.0
    period = opts.period_s or control_s
    validity_s = period * core.validity_min / config.time.control_step_min
    align = opts.align if opts.align is not None else opts.period_s is None
    stop = opts.stop or threading.Event()
    keys = Keys(bus.site)
    inbox = Inbox()
    steps = 0
    with open_session(bus) as session:
        subs = [
            subscribe(session, keys.all_status, inbox, EVStatus, "status"),
            subscribe(session, keys.all_gateway_status, inbox, (EVStatusBatch, EVStatusColumns), "batch"),
            subscribe(session, keys.all_pv, inbox, PVSample, "pv"),
        ]
        tel_pub = session.declare_publisher(keys.telemetry, congestion_control=zenoh.CongestionControl.DROP)
        token = session.liveliness().declare_token(keys.alive(SERVICE))
        try:
            first = now()
            wait0 = (math.ceil(first / period) * period - first) if align else period
            t_next = time.monotonic() + wait0
            while not stop.is_set() and (opts.max_steps is None or steps < opts.max_steps):
                while (left := t_next - time.monotonic()) > 0 and not stop.is_set():
                    try:
                        tag, key, msg = inbox.get(timeout=min(left, 0.5))
                    except queue.Empty:
                        continue
                    _take(core, opts, tag, key, msg)
                if stop.is_set():
                    break
                while True:  # whatever has arrived by now is "the latest status"
                    try:
                        _take(core, opts, *inbox.q.get_nowait())
                    except queue.Empty:
                        break
                _publish(session, keys, core.control_live(now(), validity_s), tel_pub)
                steps += 1
                if on_step is not None:
                    on_step(core)
                t_next += period
                if t_next < time.monotonic():  # overran (a stalled machine): skip, never burst
                    t_next = time.monotonic() + period
        finally:
            token.undeclare()
            for s in subs:
                s.undeclare()
            tel_pub.undeclare()
    return steps


def _take(core: AggregatorCore, opts: LiveOptions, tag: str, key: str, msg) -> None:
    if tag in ("status", "batch"):
        take_statuses(core, tag, key, msg)
    elif tag == "pv":
        if msg.feed_id == opts.feed_id:
            core.on_pv_live(msg)
        else:
            core.reject("unknown_feed")
