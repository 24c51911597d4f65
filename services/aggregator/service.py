"""aggregator: statuses and PV in → `AggregatorCore` → commands, telemetry and the lockstep ack out."""

from __future__ import annotations

import json
import queue
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from common.control.beliefs import StayPredictor
from common.control.policy import Policy
from common.model.config import Case, Config
from common.sim.records import DaySummary, SimResult
from common.wire.bus import (
    ROWS,
    BusConfig,
    BusTimeoutError,
    Inbox,
    Keys,
    LivelinessWatch,
    Stream,
    Streams,
    ev_id_of,
    open_session,
    publisher,
    put,
    rows_on_own_keys,
    settle_heap,
    subscribe,
)
from common.wire.columns import EVStatusColumns
from common.wire.fast import command_payload
from common.wire.messages import EVStatus, EVStatusBatch, MessageError, PVSample, ReferenceSchedule, Tick, decode, pack
from common.wire.rows import StatusRows
from services.aggregator.charge_commands import Command
from services.aggregator.core import AggregatorCore, StepOutput
from services.reference_feed.curve import Curve, CurveFeeder

SERVICE = "aggregator"
JOIN_QUIET_S = 0.3  # joining mid-run: how long to let in-flight statuses arrive before asking the stations


@dataclass
class AggregatorOptions:
    feed_id: str = "site"
    start_timeout_s: float = 120.0  # until the first tick
    step_timeout_s: float = 60.0  # between the messages of a run
    pv_wait_s: float = 5.0  # a live PV feed whose sample is this late: the step goes on without it (held value)
    flags: dict[str, str] = field(default_factory=dict)  # degraded start-up conditions (policy fallback)
    # The simulated fleet's `E` for the summary (sim mode; handed in by the simulator's side, never controlled on).
    expected_daily_kwh: float | None = None
    reference: Curve | None = None  # the purchased curve from a file (`--reference`), beside the bus's
    drivers: StayPredictor | None = None  # a driver model to plan departures with (docs/design.md §9.7)


STATUS_TAGS = ("status", "status" + ROWS, "batch")  # what `take_statuses` takes


def take_statuses(core: AggregatorCore, tag: str, key: str, msg: object) -> dict[float, int]:
    """Apply one station message (a status, per-EV statuses drained together, or a gateway batch); the status
    messages it counts for, by the instant they describe (the lockstep waits for the tick's count).

    A status published under another EV's key is rejected and not counted (lockstep and live alike).
    """
    if tag == "status" + ROWS:
        return take_status_rows(core, msg)  # type: ignore[arg-type]
    if tag == "status":
        if ev_id_of(key) != msg.ev_id:  # type: ignore[attr-defined]
            # Counted and logged (the inbox's log): the ACL lets a station use any of its own keys,
            # so only the message says which EV it speaks for.
            core.rejected.add("key_mismatch", source=key, detail=f"a status of {msg.ev_id}")  # type: ignore[attr-defined]
            return {}
        core.on_status(msg)  # type: ignore[arg-type]
    elif isinstance(msg, EVStatusColumns):
        core.on_status_columns(msg)
    else:
        for s in msg.statuses:  # type: ignore[attr-defined]
            core.on_status(s, msg.gateway_id)  # type: ignore[attr-defined]
    return {msg.time: 1}  # type: ignore[attr-defined]


def take_status_rows(core: AggregatorCore, rows: StatusRows) -> dict[float, int]:
    """`take_statuses` of per-EV statuses as rows: a row under another EV's key is rejected, the rest applied."""
    rows = rows_on_own_keys(rows, core.rejected, "a status of")
    if not len(rows):
        return {}
    core.on_status_rows(rows)  # type: ignore[arg-type]
    return Counter(rows.time.tolist())


def take_reference(core: AggregatorCore, msg: ReferenceSchedule) -> None:
    core.on_reference(msg)


def query_references(session: zenoh.Session, keys: Keys, inbox: Inbox, core: AggregatorCore,
                     timeout_s: float = 5.0) -> int:
    """Ask the reference feed's queryable for the schedules in force (a late or restarted aggregator) and
    apply them, oldest first: the curve the feed holds. Returns how many it applied.

    The replies bypass the order check (a schedule applied twice leaves the curve as it was), so the
    subscription's copy of one, if it comes after, is not taken for a replay.
    """
    got = []
    # Every schedule the feeds hold, all on one key: no consolidation (zenoh's default keeps one reply a key).
    replies = session.get(keys.reference, timeout=timeout_s, target=zenoh.QueryTarget.ALL,
                          consolidation=zenoh.ConsolidationMode.NONE)
    for sample in [r.ok for r in replies if r.ok is not None]:
        try:
            got.append(decode(sample.payload.to_bytes(), ReferenceSchedule))
        except MessageError as exc:
            inbox.reject(exc.reason, str(sample.key_expr), str(exc))
    for msg in sorted(got, key=lambda m: (m.time, m.seq)):
        core.on_reference(msg)
    return len(got)


def subscriptions(session: zenoh.Session, keys: Keys, inbox: Inbox, case: Case) -> list[zenoh.Subscriber]:
    """What an aggregator listens to, lockstep and live: statuses, PV, the purchased curve (tracking cases)."""
    subs = [
        subscribe(session, keys.all_status, inbox, EVStatus, "status", bulk=True),
        subscribe(session, keys.all_gateway_status, inbox, (EVStatusBatch, EVStatusColumns), "batch"),
        subscribe(session, keys.all_pv, inbox, PVSample, "pv"),
    ]
    if case is not Case.pv:
        subs.append(subscribe(session, keys.reference, inbox, ReferenceSchedule, "reference"))
    return subs


def take_pv(core: AggregatorCore, feed_id: str, key: str, msg: PVSample, live: bool) -> None:
    """Apply a PV sample of the feed we follow; another feed's is rejected (counted and logged)."""
    if msg.feed_id != feed_id:
        core.rejected.add("unknown_feed", source=key, detail=f"feed {msg.feed_id!r}; following {feed_id!r}")
    elif live:
        core.on_pv_live(msg)
    else:
        core.on_pv(msg)


@dataclass
class Outbound:
    """The aggregator's declared publishers for its outputs (steady streams, `common.wire.bus.publisher`).

    Declared at start-up, before the aggregator's liveliness token: whoever reacts to the token is
    then heard of in time (bus.py). Per-EV commands go by `put` (one key per EV).
    """

    telemetry: Stream
    gateways: Streams  # command batches, one publisher per gateway

    @classmethod
    def declare(cls, session: zenoh.Session, keys: Keys) -> Outbound:
        # Telemetry is for humans: DROP, so a slow monitor never stalls control.
        return cls(publisher(session, keys.telemetry, reliable=False), Streams(session))

    def undeclare(self) -> None:
        self.telemetry.undeclare()
        self.gateways.undeclare()


def _publish(session: zenoh.Session, keys: Keys, out: StepOutput, pubs: Outbound) -> int:
    batches: dict[str, list[Command]] = {}
    for gateway, cmd in out.commands:
        if gateway is None:
            put(session, keys.cmd(cmd.ev_id), command_payload(*cmd))
        else:
            batches.setdefault(gateway, []).append(cmd)
    for gateway, cmds in batches.items():
        pubs.gateways.put(keys.gateway_cmd(gateway), pack({
            "v": 1, "seq": cmds[-1].seq, "time": cmds[0].time, "gateway_id": gateway,
            "commands": [c._asdict() for c in cmds],
        }))
    for cols in out.columns:
        pubs.gateways.put(keys.gateway_cmd(cols["gateway_id"]), pack(cols))
    if out.telemetry is not None:
        pubs.telemetry.put(out.telemetry)
    return out.n_commands


def run_aggregator(config: Config, bus: BusConfig, case: Case, policy: Policy, opts: AggregatorOptions,
                   core_hook: Callable[[AggregatorCore], None] | None = None,
                   on_day_end: Callable[[DaySummary], None] | None = None,
                   on_tick: Callable[[AggregatorCore, Tick, StepOutput], None] | None = None) -> SimResult:
    """Serve one lockstep run (until the simulator's closing tick); return its records.

    Started while a run is going on (a restart), it joins at the next tick: the statuses of that step
    it missed come from the stations' queryable (`recover_statuses`).
    """
    core = AggregatorCore(config, case, policy, opts.expected_daily_kwh, drivers=opts.drivers)
    core.records.on_day_end = on_day_end
    core.flags.update(opts.flags)
    feeder = CurveFeeder(opts.reference, config.time.calendar()) if opts.reference is not None else None
    if core_hook is not None:
        core_hook(core)
    keys = Keys(bus.site)
    inbox = Inbox(SERVICE, rejected=core.rejected, step_s=config.time.sim_step_min * 60.0,
                  skew_s=config.clock_skew_s())
    with open_session(bus) as session:
        subs = [*subscriptions(session, keys, inbox, case), subscribe(session, keys.clock, inbox, Tick, "tick")]
        services = LivelinessWatch(session, keys.alive("*"), on_change=inbox.on_simulator)
        pubs = Outbound.declare(session, keys)
        ack = publisher(session, keys.ack)
        token = session.liveliness().declare_token(keys.alive(SERVICE))
        try:
            seq = 0
            got: dict[float, int] = {}  # status messages counted by the instant they describe
            tick: Tick | None = None
            first = True  # no tick served yet (a core that starts mid-run joins at any tick)
            timeout = opts.start_timeout_s
            started = time.monotonic()
            pv_wait_since: float | None = None
            short_since: float | None = None  # when the pending tick was found short of statuses
            recovered_at: float | None = None  # the instant whose statuses were asked of the stations
            asked_reference: float | None = None  # the instant for which the reference feed was asked
            settle_heap()
            while True:
                wait = timeout
                if pv_wait_since is not None:
                    wait = max(0.0, pv_wait_since + opts.pv_wait_s - time.monotonic())
                elif short_since is not None and recovered_at != tick.time:
                    wait = max(0.0, short_since + JOIN_QUIET_S - time.monotonic())
                try:
                    tag, key, msg = inbox.get(timeout=wait)
                except queue.Empty:
                    tag = None  # a late PV sample, a quiet moment to recover in, or a paced simulator
                    if wait == timeout:
                        if not services.alive("charger_sim"):
                            raise BusTimeoutError(
                                f"aggregator: no message from the simulator in {timeout:g} s") from None
                        continue  # the stations are up: a slow pace (--speed below 1), not a lost peer
                timeout = opts.step_timeout_s
                if tag in STATUS_TAGS:
                    for t, n in take_statuses(core, tag, key, msg).items():
                        got[t] = got.get(t, 0) + n
                elif tag == "pv":
                    take_pv(core, opts.feed_id, key, msg, live=False)
                elif tag == "reference":
                    take_reference(core, msg)
                elif tag == "tick":
                    if tick is None or msg.time != tick.time:
                        short_since = None
                    tick = msg  # a newer tick replaces one we could not serve (the stations moved on)
                if tick is None:
                    continue
                need = tick.statuses or 0
                if got.get(tick.time, 0) < need and recovered_at != tick.time:
                    # Short of statuses: they may still be on their way (subscriptions deliver on
                    # threads of their own), or be lost — sent before we (re)joined, or dropped on
                    # the way. Once the step has been quiet for a moment, ask the stations for them.
                    if short_since is None:
                        short_since = time.monotonic()
                    if time.monotonic() - short_since < JOIN_QUIET_S:
                        continue
                    got[tick.time] = got.get(tick.time, 0) + recover_statuses(session, keys, inbox, core, tick.time)
                    recovered_at = tick.time
                if got.get(tick.time, 0) < need:
                    continue
                if feeder is not None and core.reference is not None:  # a file's days, as they come
                    for schedule in feeder.due(tick.time):
                        core.reference.put(*schedule)
                # The purchased curve 24 h ahead (what the decision reads): published by the simulator's side
                # as the run starts; a schedule not yet received (or missed before we joined) is asked for.
                if not tick.end and core.reference_missing(tick.step, config.time.steps_per_day) \
                        and asked_reference != tick.time:
                    asked_reference = tick.time
                    query_references(session, keys, inbox, core)
                # Wait for the step's PV sample while the feed is up; in the first seconds also for a
                # feed not seen yet (its token may not have reached us), never for one that is gone.
                feed_up = services.alive("pv_feed") or (
                    time.monotonic() - started < opts.pv_wait_s and "pv_feed" not in services.down_since)
                if core.needs_pv(tick) and feed_up:
                    if pv_wait_since is None:
                        pv_wait_since = time.monotonic()
                    if time.monotonic() - pv_wait_since < opts.pv_wait_s:
                        continue
                pv_wait_since = None
                short_since = None
                if first and tick.step > 0:
                    print(f"aggregator: joined the run at step {tick.step}", file=sys.stderr, flush=True)
                out = core.on_tick(tick)
                first = False
                n = _publish(session, keys, out, pubs)
                if on_tick is not None:  # the site's history: the step is recorded before the stations go on
                    on_tick(core, tick, out)
                seq += 1
                ack.put(Tick(seq=seq, time=tick.time, step=tick.step, end=tick.end, commands=n))
                inbox.new_window(tick.time)
                got = {t: n for t, n in got.items() if t > tick.time}
                if tick.end:
                    break
                tick = None
        finally:
            token.undeclare()
            services.undeclare()
            for s in subs:
                s.undeclare()
            pubs.undeclare()
            ack.undeclare()
            time.sleep(0)  # let zenoh flush the last ack before the session closes
    rejected = json.dumps(core.rejected.snapshot(), sort_keys=True)
    print(f"aggregator: {inbox.accepted} messages accepted, rejected {rejected}", file=sys.stderr, flush=True)
    return core.result()


def recover_statuses(session: zenoh.Session, keys: Keys, inbox: Inbox, core: AggregatorCore, at: float | None,
                     timeout_s: float = 5.0) -> int:
    """Ask the stations' queryables (docs/gateways.md) for their statuses last published — of the instant
    `at` (lockstep), or whatever they hold (None: live, at start and on rejoin) — and apply those not yet seen.

    Returns how many status messages that added (the lockstep count). Replies pass the same
    checks as published samples; one already received is skipped without counting it as rejected, and the
    subscription's copy of one applied here, should it come after, is dropped uncounted too (`Inbox.recovered`).
    """
    added = 0
    for selector in (keys.all_status, keys.all_gateway_status):
        replies = [r.ok for r in session.get(selector, timeout=timeout_s, target=zenoh.QueryTarget.ALL)
                   if r.ok is not None]
        for sample in sorted(replies, key=lambda r: str(r.key_expr)):
            key = str(sample.key_expr)
            tag = "status" if selector == keys.all_status else "batch"
            model = EVStatus if tag == "status" else (EVStatusBatch, EVStatusColumns)
            try:
                msg = decode(sample.payload.to_bytes(), model)
            except MessageError as exc:
                inbox.reject(exc.reason, key, str(exc))
                continue
            if (at is not None and msg.time != at) or inbox.guard.order(key, msg.seq, msg.time) is not None:
                continue  # another instant, or already received on the subscription
            added += sum(take_statuses(core, tag, key, msg).values())
            inbox.recovered(key, msg.seq)
    return added


def write_results(result: SimResult, config: Config, out_dir: Path) -> None:
    """The files `evfleet simulate` writes, from the bus run's records."""
    from common.sim.results import write_summary, write_trace

    out_dir.mkdir(parents=True, exist_ok=True)
    write_summary(result, config, out_dir / "summary.json")
    write_trace(result, out_dir / "trace.csv")
    if result.days:
        from common.sim.results import plot_last_day

        plot_last_day(result, out_dir / "power_last_day.png")
