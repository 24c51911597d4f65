"""aggregator: statuses and PV in → `AggregatorCore` → commands, telemetry and the lockstep ack out."""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common.bus import BusConfig, BusTimeoutError, Inbox, Keys, ev_id_of, open_session, put, subscribe
from common.config import Case, Config
from common.messages import EVStatus, EVStatusBatch, EVStatusColumns, PVSample, Tick, encode, pack
from common.policy import Policy
from common.simulator import DaySummary, SimResult
from services.aggregator.core import AggregatorCore, Command, StepOutput

SERVICE = "aggregator"


@dataclass
class AggregatorOptions:
    feed_id: str = "site"
    start_timeout_s: float = 120.0  # until the first tick
    step_timeout_s: float = 60.0  # between the messages of a run


def take_statuses(core: AggregatorCore, tag: str, key: str, msg: object) -> int:
    """Apply one station message (a status or a gateway batch); 1 if it counts as a status message.

    A status published under another EV's key is rejected and not counted (lockstep and live alike).
    """
    if tag == "status":
        if ev_id_of(key) != msg.ev_id:  # type: ignore[attr-defined]
            core.reject("key_mismatch")
            return 0
        core.on_status(msg)  # type: ignore[arg-type]
    elif isinstance(msg, EVStatusColumns):
        core.on_status_columns(msg)
    else:
        for s in msg.statuses:  # type: ignore[attr-defined]
            core.on_status(s, msg.gateway_id)  # type: ignore[attr-defined]
    return 1


def _publish(session: zenoh.Session, keys: Keys, out: StepOutput, tel_pub: zenoh.Publisher) -> int:
    batches: dict[str, list[Command]] = {}
    for gateway, cmd in out.commands:
        if gateway is None:
            put(session, keys.cmd(cmd.ev_id), pack(cmd._asdict()))
        else:
            batches.setdefault(gateway, []).append(cmd)
    for gateway, cmds in batches.items():
        put(session, keys.gateway_cmd(gateway), pack({
            "v": 1, "seq": cmds[-1].seq, "time": cmds[0].time, "gateway_id": gateway,
            "commands": [c._asdict() for c in cmds],
        }))
    for cols in out.columns:
        put(session, keys.gateway_cmd(cols["gateway_id"]), pack(cols))
    if out.telemetry is not None:
        tel_pub.put(encode(out.telemetry))
    return out.n_commands


def run_aggregator(config: Config, bus: BusConfig, case: Case, policy: Policy, opts: AggregatorOptions,
                   core_hook: Callable[[AggregatorCore], None] | None = None,
                   on_day_end: Callable[[DaySummary], None] | None = None) -> SimResult:
    """Serve one lockstep run (until the simulator's closing tick); return its records."""
    core = AggregatorCore(config, case, policy)
    core.on_day_end = on_day_end
    if core_hook is not None:
        core_hook(core)
    keys = Keys(bus.site)
    inbox = Inbox()
    with open_session(bus) as session:
        subs = [
            subscribe(session, keys.all_status, inbox, EVStatus, "status"),
            subscribe(session, keys.all_gateway_status, inbox, (EVStatusBatch, EVStatusColumns), "batch"),
            subscribe(session, keys.all_pv, inbox, PVSample, "pv"),
            subscribe(session, keys.clock, inbox, Tick, "tick"),
        ]
        tel_pub = session.declare_publisher(keys.telemetry, congestion_control=zenoh.CongestionControl.DROP)
        token = session.liveliness().declare_token(keys.alive(SERVICE))
        try:
            seq = 0
            got_status = 0  # status messages since the last tick
            tick: Tick | None = None
            timeout = opts.start_timeout_s
            while True:
                try:
                    tag, key, msg = inbox.get(timeout=timeout)
                except queue.Empty:
                    raise BusTimeoutError(f"aggregator: no message from the simulator in {timeout:g} s") from None
                timeout = opts.step_timeout_s
                if tag in ("status", "batch"):
                    got_status += take_statuses(core, tag, key, msg)
                elif tag == "pv":
                    if msg.feed_id == opts.feed_id:
                        core.on_pv(msg)
                    else:
                        core.reject("unknown_feed")
                elif tag == "tick":
                    tick = msg
                if tick is None or got_status < (tick.statuses or 0) or core.needs_pv(tick):
                    continue
                out = core.on_tick(tick)
                n = _publish(session, keys, out, tel_pub)
                seq += 1
                put(session, keys.ack, Tick(seq=seq, time=tick.time, step=tick.step, end=tick.end, commands=n))
                got_status -= tick.statuses or 0
                if tick.end:
                    break
                tick = None
        finally:
            token.undeclare()
            for s in subs:
                s.undeclare()
            tel_pub.undeclare()
            time.sleep(0)  # let zenoh flush the last ack before the session closes
    for reason, count in inbox.rejected.items():
        core.rejected[reason] = core.rejected.get(reason, 0) + count
    return core.result()


def write_results(result: SimResult, config: Config, out_dir: Path) -> None:
    """The files `evfleet simulate` writes, from the bus run's records."""
    from common.results import write_summary, write_trace

    out_dir.mkdir(parents=True, exist_ok=True)
    write_summary(result, config, out_dir / "summary.json")
    write_trace(result, out_dir / "trace.csv")
    if result.days:
        from common.results import plot_last_day

        plot_last_day(result, out_dir / "power_last_day.png")
