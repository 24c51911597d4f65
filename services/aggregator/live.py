"""`evfleet aggregator --live`: the control loop on the wall clock, for real stations.

No simulator tick: stations and gateways publish statuses whenever they like (per-EV `EVStatus`,
or `EVStatusBatch` / `EVStatusColumns` from a gateway); the loop keeps the latest of every EV and,
every control step of wall time (aligned to the wall clock: :00, :20, :40 by default), runs the
same `AggregatorCore.control_live` → `Controller` calls as lockstep, publishes a command to every
plugged EV (valid for a control step plus half a simulation step, scaled with the period) and the
telemetry. A station whose command expires charges at full power, so a lost aggregator never
strands a driver. The period is injectable (`--period`, tests) and so is the clock.

Presence (`services.aggregator.presence`): before every control step the EVs of a station or
gateway whose liveliness token has been gone for longer than `presence_grace_s` are taken as
unavailable (`AggregatorCore.drop_sources`) and named in `flags["stations"]`; a router restart
(every token drops at once, our own link too) declares nobody gone.

Between decisions an EV that plugs in gets its command at once (idle, or full power when already
critical), never the stations' fail-safe. At start, and whenever the router link comes back, the
aggregator asks the stations' queryables for their latest statuses and the reference feed's for
the purchased curve (docs/gateways.md); with EVs known at start it decides at once, then on the
wall-clock grid. The curve comes from the bus (`evfleet/<site>/reference`) or a file
(`reference`); without one the control steps follow 0 kW, flagged in telemetry.
"""

from __future__ import annotations

import math
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from common.control.beliefs import StayPredictor
from common.control.policy import Policy
from common.model.config import Case, Config
from common.wire.bus import BusConfig, Inbox, Keys, open_session
from services.aggregator.core import AggregatorCore
from services.aggregator.presence import Presence, PresenceState
from services.aggregator.service import (
    SERVICE,
    STATUS_TAGS,
    Outbound,
    _publish,
    query_references,
    recover_statuses,
    subscriptions,
    take_pv,
    take_reference,
    take_statuses,
)
from services.reference_feed.curve import Curve, CurveFeeder

# 30 s: a dead station's EVs are out at the next control step (20 min) all the same, while a
# router restart (the clients are back ≤ ~4 s after it listens again: zenoh's retry backoff) or a
# wallbox's quick reboot is never taken for a death. Wall seconds, not scaled with `--period`: it
# is about the bus, not about control.
PRESENCE_GRACE_S = 30.0
NAMES_SHOWN = 10  # a flag or log line names at most this many stations (a site-wide outage stays one line)

# A station may publish as often as it likes (on change, every second): a control step is too long
# a window for the flood caps, so live mode counts them per second of wall time.
LIVE_WINDOW_S = 1.0


@dataclass
class LiveOptions:
    feed_id: str = "site"
    period_s: float | None = None  # control period, wall seconds (default: the config's control step)
    align: bool | None = None  # fire on multiples of the period of wall time (default: when the period is the config's)
    max_steps: int | None = None  # stop after this many control steps (tests); None: until stopped
    stop: threading.Event | None = None
    presence_grace_s: float = PRESENCE_GRACE_S  # a station's token gone this long (wall s): its EVs are unavailable
    flags: dict[str, str] = field(default_factory=dict)  # degraded start-up conditions (policy fallback)
    reference: Curve | None = None  # the purchased curve from a file (beside, or instead of, the bus's)
    validity_s: float | None = None  # commands' validity in the clock's seconds (default: 1.25 periods)
    query_timeout_s: float = 2.0  # how long the start-up and rejoin queries wait for replies
    drivers: StayPredictor | None = None  # a driver model to plan departures with (docs/design.md §9.7)
    clock_speed: float = 1.0  # the clock's seconds per wall second (a simulated site sped up; 1: a real one)
    # Wall s an aligned step waits after its instant for that instant's statuses (then decides as of the instant).
    settle_s: float = 0.0
    # After every control step's commands are out: (core, how late it started, how long it took), wall s; the
    # site's history (services.aggregator.autonomy) records it there.
    on_control: Callable[[AggregatorCore, float, float], None] | None = None
    core_hook: Callable[[AggregatorCore], None] | None = None  # called with the core before anything reaches it


def run_live(config: Config, bus: BusConfig, case: Case, policy: Policy, opts: LiveOptions,
             now: Callable[[], float] = time.time, on_step: Callable[[AggregatorCore], None] | None = None) -> int:
    """Control on the wall clock until stopped (Ctrl-C, `opts.stop`, `opts.max_steps`); return the steps run."""
    core = AggregatorCore(config, case, policy, drivers=opts.drivers)
    core.flags.update(opts.flags)
    if opts.core_hook is not None:
        opts.core_hook(core)
    control_s = config.time.control_step_min * 60.0
    period = opts.period_s or control_s / opts.clock_speed
    validity_s = opts.validity_s or period * opts.clock_speed * core.validity_min / config.time.control_step_min
    align = opts.align if opts.align is not None else opts.period_s is None
    stop = opts.stop or threading.Event()
    keys = Keys(bus.site)
    # One rejection count in telemetry. The inbox's clock is set once a live window (a wall second): a clock sped
    # up moves on by `clock_speed` seconds meanwhile, which a message's stamp may then be ahead of.
    inbox = Inbox(SERVICE, rejected=core.rejected,
                  skew_s=max(config.clock_skew_s(), 2.0 * LIVE_WINDOW_S * opts.clock_speed))
    feeder = CurveFeeder(opts.reference, config.time.calendar()) if opts.reference is not None else None
    steps = 0

    def feed_file() -> None:
        if feeder is not None and core.reference is not None:
            for schedule in feeder.due(now()):
                core.reference.put(*schedule)

    with open_session(bus) as session:
        presence = Presence(session, keys, opts.presence_grace_s)
        watch = _PresenceLog(opts.presence_grace_s)
        subs = subscriptions(session, keys, inbox, case)
        pubs = Outbound.declare(session, keys)
        token = session.liveliness().declare_token(keys.alive(SERVICE))

        def recover() -> int:
            """The stations' latest statuses and the feed's curve, from their queryables (start, rejoin)."""
            inbox.new_window(now())
            n = recover_statuses(session, keys, inbox, core, None, opts.query_timeout_s)
            if case is not Case.pv:
                query_references(session, keys, inbox, core, opts.query_timeout_s)
            return n

        try:
            feed_file()
            first = now()
            grid = period * opts.clock_speed  # the control period on the clock
            wait0 = (math.ceil(first / grid) * grid - first) / opts.clock_speed if align else period
            # With a settle time, an aligned step decides as of its instant on the grid, once the statuses of that
            # instant had `settle_s` to arrive (stations metering on the same grid publish just after it).
            t_grid = math.ceil(first / grid) * grid if align and opts.settle_s > 0 else None
            t_next = time.monotonic() + wait0 + opts.settle_s
            if recover():  # a (re)started aggregator with EVs to serve decides now, not at the next step
                _drain(core, opts, inbox)
                watch.apply(core, presence, time.monotonic())
                _publish(session, keys, core.control_live(now(), validity_s), pubs)
            outages = presence.link_status()[1]
            t_window = time.monotonic()
            while not stop.is_set() and (opts.max_steps is None or steps < opts.max_steps):
                while (left := t_next - time.monotonic()) > 0 and not stop.is_set():
                    if time.monotonic() >= t_window:  # live flood caps count per second, not per control step
                        inbox.new_window(now())
                        t_window = time.monotonic() + LIVE_WINDOW_S
                        link_up, n_out, _ = presence.link_status()
                        if link_up and n_out != outages:  # back on the router: what we missed meanwhile
                            outages = n_out
                            recover()
                    try:
                        tag, key, msg = inbox.get(timeout=min(left, LIVE_WINDOW_S))
                    except queue.Empty:
                        continue
                    _take(core, opts, tag, key, msg)
                    if _drain(core, opts, inbox) or tag in STATUS_TAGS:
                        _publish(session, keys, core.admit_live(now(), validity_s), pubs)  # plugged in just now
                if stop.is_set():
                    break
                started = time.monotonic()
                _drain(core, opts, inbox)  # whatever has arrived by now is "the latest status"
                # After the drain: statuses a dead station sent before dying are dropped with it.
                watch.apply(core, presence, time.monotonic())
                feed_file()
                out = core.control_live(now() if t_grid is None else t_grid, validity_s)
                # Recorded (the site's history, one transaction) before it goes out: a stop between the two must
                # not leave commands out that the history never saw (only kill -9 loses the step in flight).
                if opts.on_control is not None:
                    opts.on_control(core, started - t_next, time.monotonic() - started)
                _publish(session, keys, out, pubs)
                steps += 1
                if on_step is not None:
                    on_step(core)
                t_next += period
                if t_grid is not None:
                    t_grid += grid
                if t_next < time.monotonic():  # overran (a stalled machine): skip, never burst
                    t_next = time.monotonic() + period
                    t_grid = None  # off the grid from here: each step decides as of its own instant
        finally:
            token.undeclare()
            presence.close()
            for s in subs:
                s.undeclare()
            pubs.undeclare()
    return steps


def _names(ids: set[str]) -> str:
    shown = sorted(ids)[:NAMES_SHOWN]
    more = len(ids) - len(shown)
    return ", ".join(shown) + (f", … (+{more} more)" if more else "")


class _PresenceLog:
    """Presence → the core (drop, flag) once per control step; one stderr line per change, never per step."""

    def __init__(self, grace_s: float, write: Callable[[str], None] | None = None) -> None:
        self.grace_s = grace_s
        self.write = write or (lambda line: print(line, file=sys.stderr, flush=True))
        self.gone: set[str] = set()
        self.outages = 0
        self.link_up = True

    def apply(self, core: AggregatorCore, presence: PresenceState, now_mono: float) -> set[str]:
        gone = presence.gone(now_mono)
        dropped = core.drop_sources(gone)  # every step: EVs stay out even if a stray status came in
        if gone:
            core.flags["stations"] = f"{len(gone)} gone > {self.grace_s:g} s: {_names(gone)}"
        else:
            core.flags.pop("stations", None)
        new, back = gone - self.gone, self.gone - gone
        if new:
            what = f"station {_names(new)}" if len(new) == 1 else f"{len(new)} stations ({_names(new)})"
            self.write(f"{SERVICE}: presence: {what} gone (no liveliness token for > {self.grace_s:g} s): "
                       f"{dropped} plugged EV(s) now unavailable")
        if back:
            what = f"station {_names(back)}" if len(back) == 1 else f"{len(back)} stations ({_names(back)})"
            self.write(f"{SERVICE}: presence: {what} back (token returned; EVs count again as they report)")
        self.gone = gone
        # The link as of this step: one line when it is lost, one when it is back (an outage that began
        # and ended between two steps gets only the second), however often zenoh reported it.
        link_up, outages, last_s = presence.link_status()
        if not link_up and (self.link_up or outages != self.outages):
            self.write(f"{SERVICE}: presence: router link lost; station absence not counted until it is back")
        elif link_up and (not self.link_up or outages != self.outages):
            self.write(f"{SERVICE}: presence: router link back after {last_s:.1f} s without it")
        self.link_up, self.outages = link_up, outages
        return gone


def _take(core: AggregatorCore, opts: LiveOptions, tag: str, key: str, msg) -> None:
    if tag in STATUS_TAGS:
        take_statuses(core, tag, key, msg)
    elif tag == "pv":
        take_pv(core, opts.feed_id, key, msg, live=True)
    elif tag == "reference":
        take_reference(core, msg)


def _drain(core: AggregatorCore, opts: LiveOptions, inbox: Inbox) -> bool:
    """Take everything queued; whether a station message was among it."""
    statuses = False
    while True:
        try:
            tag, key, msg = inbox.get_nowait()
        except queue.Empty:
            return statuses
        _take(core, opts, tag, key, msg)
        statuses |= tag in STATUS_TAGS
