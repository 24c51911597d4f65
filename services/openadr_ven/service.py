"""openadr_ven: the site as an OpenADR 2.0b VEN; the VTN's events become the curve on `evfleet/<site>/reference`.

`evfleet openadr-ven --vtn-url URL --ven-name NAME` registers with the VTN (again and again, backing off,
while it cannot), registers a `TELEMETRY_USAGE` report of the fleet's power (from the aggregator's
telemetry), syncs the events in force, and from then on polls. Each event is parsed, opted in or out
(`services.openadr_ven.signals`), answered, and the curve it changes is published at once through the
reference feed's `ReferencePublisher` (its queryable serves a late aggregator). Its liveliness token
`alive/openadr_ven` is declared once it is enrolled and has published what the first sync gave.

Once a second it looks at the VTN: no valid answer for `vtn_timeout_s` flags the curve in force as the
last accepted one (carried on a republication, shown in the aggregator's telemetry as
`reference_feed`), until the VTN answers again; the VTN's HTTP Date beyond `max_clock_skew_s` from our
clock moves event times onto ours, flagged. docs/openadr.md has the rules.
"""

from __future__ import annotations

import asyncio
import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from openleadr import enums, objects

from common.control.reference import ReferenceCurve
from common.model.config import Config
from common.model.openadr import OpenADRConfig
from common.wire.bus import BusConfig, Keys, open_session
from common.wire.messages import MessageError, Telemetry, Tick, decode
from services.openadr_ven.client import Ven
from services.openadr_ven.core import VenCore
from services.openadr_ven.signals import EventBook, OptRule
from services.reference_feed.curve import CurveFeeder, load_curve
from services.reference_feed.service import ReferencePublisher

SERVICE = "openadr_ven"
logging.getLogger("openleadr").setLevel(logging.WARNING)  # openleadr logs every poll at INFO


@dataclass
class VenOptions:
    vtn_url: str
    ven_name: str
    sim_clock: bool = False  # the simulator's ticks are the clock (`evfleet up --reference openadr`)
    check_s: float = 1.0  # how often the VTN's reachability, the clock and the base curve's days are looked at
    stop: threading.Event | None = None


def opt_rule(config: Config) -> OptRule:
    """The opt rule's figures: `[openadr]`'s, else the site's limit (or its stations' maxima) and its fleet's E."""
    ven = config.openadr
    capacity = ven.capacity_kw or config.site.max_kw
    if capacity is None:
        from common.model.fleet import draw_chargers

        capacity = float(draw_chargers(config)[0].sum())
    expected = ven.expected_daily_kwh
    if expected is None:
        from common.sim.simulator import simulated_daily_kwh

        expected = simulated_daily_kwh(config)
    return OptRule(capacity_kw=float(capacity), expected_daily_kwh=float(expected), energy_margin=ven.energy_margin,
                   mode=ven.opt)


class _Latest:
    """The latest message of one kind from a zenoh callback thread (telemetry, the simulator's tick)."""

    def __init__(self, model: type, counts, reason: str) -> None:
        self.model, self.counts, self.reason = model, counts, reason
        self.msg = None
        self.at: float | None = None  # monotonic receipt

    def __call__(self, sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), self.model)
        except MessageError:
            self.counts[self.reason] += 1
            return
        if self.msg is None or msg.time >= self.msg.time:
            self.msg, self.at = msg, time.monotonic()


def run_openadr_ven(config: Config, bus: BusConfig, opts: VenOptions, now: Callable[[], float] = time.time,
                    log: Callable[[str], None] | None = None) -> dict:
    """Be the site's VEN until stopped (Ctrl-C, SIGTERM, `opts.stop`); return the counters."""
    say = log or (lambda line: print(f"{SERVICE}: {line}", file=sys.stderr, flush=True))
    calendar = config.time.calendar()
    step_s = config.time.sim_step_min * 60.0
    ven_cfg = config.openadr
    stop = opts.stop or threading.Event()
    keys = Keys(bus.site)
    book = EventBook(calendar.epoch_s, step_s, simple_levels=dict(ven_cfg.simple_levels),
                     base=ReferenceCurve(calendar.epoch_s, step_s))
    feeder = CurveFeeder(load_curve(ven_cfg.base_curve, calendar.zone), calendar) \
        if ven_cfg.base_curve is not None else None
    stats: dict = {"published": 0}

    with open_session(bus) as session:
        pub = ReferencePublisher(session, keys)
        tick = _Latest(Tick, None, "bad_tick")

        def clock() -> float:
            if not opts.sim_clock:
                return now()
            return tick.msg.time if tick.msg is not None else calendar.epoch_s  # before the first tick: the epoch

        def publish(start: float, step: float, values: list[float], price, flag) -> None:
            pub.publish(start, step, values, now_s=clock(), price=price, flag=flag)
            stats["published"] += 1

        core = VenCore(book, opt_rule(config), publish, say, default_unit=ven_cfg.default_unit)
        tick.counts = core.counts
        telemetry = _Latest(Telemetry, core.counts, "bad_telemetry")
        subs = [session.declare_subscriber(keys.telemetry, telemetry)]
        if opts.sim_clock:
            subs.append(session.declare_subscriber(keys.clock, tick))
        token = None
        sec = ven_cfg.security
        try:
            async def main() -> None:
                nonlocal token
                ven = Ven(core, clock, say, wall=now, ven_name=opts.ven_name, vtn_url=opts.vtn_url,
                          ven_id=ven_cfg.ven_id,
                          cert=str(sec.cert) if sec.cert else None, key=str(sec.key) if sec.key else None,
                          passphrase=sec.passphrase(), ca_file=str(sec.ca_file) if sec.ca_file else None,
                          vtn_fingerprint=sec.vtn_fingerprint, show_fingerprint=False,
                          disable_signature=not sec.sign, check_hostname=sec.check_hostname)
                if sec.cert is not None:
                    from openleadr.utils import certificate_fingerprint

                    say(f"our certificate's fingerprint (give it to the VTN): "
                        f"{certificate_fingerprint(sec.cert.read_bytes())}")
                _add_report(ven, ven_cfg, bus.site, telemetry, core, config.time.control_step_min * 60.0)
                try:
                    if not await _enrol(ven, ven_cfg, stop, say, feed_base):
                        return
                    feed_base()
                    token = session.liveliness().declare_token(keys.alive(SERVICE))
                    say(f"enrolled with {opts.vtn_url} as venID {ven.ven_id} (registration {ven.registration_id}); "
                        f"polling every {ven.poll_frequency.total_seconds():g} s")
                    ven.scheduler.add_job(ven._poll, trigger="interval", seconds=ven.poll_frequency.total_seconds())
                    ven.scheduler.start()
                    poll_s = ven.poll_frequency.total_seconds()
                    timeout = ven_cfg.vtn_timeout_s or max(10.0, 3 * poll_s)
                    lost = False
                    while not stop.is_set():
                        await asyncio.sleep(opts.check_s)
                        t = clock()
                        feed_base()
                        quiet = time.monotonic() - (ven.last_ok or 0.0)
                        if quiet > timeout and not lost:
                            lost = True
                            core.counts["vtn_lost"] += 1
                            since = datetime.fromtimestamp(t - quiet, UTC).strftime("%H:%M:%S UTC")
                            say(f"no answer from the VTN for {quiet:.0f} s ({ven.last_error}): "
                                "the last accepted schedule stays in force, flagged")
                            core.set_flag("vtn", f"unreachable since {since}: the last accepted schedule stays in "
                                          "force", t)
                        elif quiet <= timeout and lost:
                            lost = False
                            say("the VTN answers again")
                            core.set_flag("vtn", None, t)
                        if not opts.sim_clock:  # a simulated day's clock is not the VTN's to compare
                            _clock_skew(ven, core, ven_cfg, t, say)
                        core.forget(t)
                finally:
                    if ven.client_session is not None:
                        await ven.stop()

            def feed_base() -> None:
                if feeder is None:
                    return
                t = clock()
                for start, step, values in feeder.due(t):
                    book.base.put(start, step, values)
                    core.publish_steps(book.step_of(max(start, t)), book.step_after(start + step * len(values)), t,
                                       zero_unknown=False)

            try:
                asyncio.run(main())
            except KeyboardInterrupt:  # SIGTERM or Ctrl-C: main() has closed the VTN session; a clean stop
                say("stopped")
        finally:
            if token is not None:
                token.undeclare()
            for s in subs:
                s.undeclare()
            pub.undeclare()
    return {**stats, **dict(core.counts)}


async def _enrol(ven: Ven, cfg: OpenADRConfig, stop: threading.Event, say: Callable[[str], None],
                 meanwhile: Callable[[], None]) -> bool:
    """Register with the VTN, retrying with a doubling wait while it cannot; then reports and the first sync.

    Returns False when stopped first. Meanwhile the base curve's days keep being published (`meanwhile`)."""
    wait = cfg.retry_s
    while not stop.is_set():
        kind, payload = await ven.query_registration()
        request_id = (payload.get("response") or {}).get("request_id") if isinstance(payload, dict) else None
        if kind is not None:
            await ven.create_party_registration(ven_id=ven.ven_id, request_id=request_id)
        if ven.registration_id:
            break
        ven.core.counts["not_registered"] += 1
        why = ven.last_error or "the VTN did not register us"
        say(f"not registered ({why}); trying again in {wait:g} s")
        meanwhile()
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline and not stop.is_set():
            await asyncio.sleep(min(0.2, wait))
        wait = min(wait * 2, cfg.retry_max_s)
    if stop.is_set():
        return False
    if ven.poll_frequency is None or ven.poll_frequency <= timedelta(0):
        ven.poll_frequency = timedelta(seconds=10)
    await ven.register_reports(ven.reports)
    if ven.reports:
        ven.report_queue_task = asyncio.get_running_loop().create_task(ven._report_queue_worker())
    await ven.sync_events()
    return True


def _add_report(ven: Ven, cfg: OpenADRConfig, site: str, telemetry: _Latest, core: VenCore, stale_s: float) -> None:
    """Offer TELEMETRY_USAGE: the fleet's power (kW) from the aggregator's telemetry, at the VTN's interval."""

    def reading() -> list[tuple[datetime, float]]:
        msg = telemetry.msg
        if msg is None:
            return []
        if time.monotonic() - (telemetry.at or 0.0) > 2 * stale_s:
            core.counts["report_stale"] += 1  # still the reading it is, stamped with its own time
        return [(datetime.fromtimestamp(msg.time, UTC), float(msg.fleet_kw))]

    ven.has_reading = lambda: telemetry.msg is not None
    ven.add_report(callback=reading, resource_id=site, measurement="REAL_POWER", unit="W", scale="k",
                   report_name=enums.REPORT_NAME.TELEMETRY_USAGE, report_specifier_id=f"{site}-fleet-power",
                   r_id=f"{site}-fleet-kw", report_duration=timedelta(seconds=cfg.report_max_s),
                   sampling_rate=objects.SamplingRate(min_period=timedelta(seconds=cfg.report_min_s),
                                                      max_period=timedelta(seconds=cfg.report_max_s)))


def _clock_skew(ven: Ven, core: VenCore, cfg: OpenADRConfig, now_s: float, say: Callable[[str], None]) -> None:
    """Beyond the tolerance, the VTN's times are moved onto our clock by the offset (whole seconds), flagged."""
    off = ven.clock_offset_s
    if off is None:
        return
    applied = float(round(off)) if abs(off) > cfg.max_clock_skew_s else 0.0
    if abs(applied - core.shift_s) < 2.0 and (applied == 0.0) == (core.shift_s == 0.0):
        return  # the Date header's 1 s and the network's jitter: no reshuffle for those
    if applied:
        core.counts["clock_skew"] += 1
        say(f"the VTN's clock is {applied:+.0f} s from ours (beyond {cfg.max_clock_skew_s:g} s): event times moved "
            "onto ours")
    else:
        say("the VTN's clock agrees with ours again")
    core.set_shift(applied, now_s, f"the VTN's clock is {applied:+.0f} s from ours: its event times moved onto ours"
                   if applied else None)
