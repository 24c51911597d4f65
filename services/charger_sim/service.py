"""charger_sim: the simulated stations. Owns the fleet (the hidden truth), speaks only messages.

Every simulation step: apply the departures and arrivals due now, publish every EV's status (so a
plug-in or unplug is seen at once), publish the tick, wait (lockstep) for the aggregator's ack,
charge under the commands in force, advance. An EV whose command has expired or never came
charges at full power: the fail-safe of docs/design.md §8.

Without an aggregator (its liveliness token gone: killed, restarting) the stations do not wait:
they run on the fail-safe, at the run's pace (or `absent_step_s` per step), and wait for acks
again once the token is back. A queryable answers with the statuses last published, so an
aggregator that (re)joins mid-run recovers its fleet view at once. The gateway declares its
presence token (`Keys.station_alive`).

The order of calls on `Fleet` is FleetSim's (events → report → decide → charge → tick), so the
trajectory is the in-process one. The simulated site's purchased curve (the case's reference, from
the fleet's hidden `E`) is published on `evfleet/<site>/reference` through the reference feed's
`ReferencePublisher` once the aggregator is up: the aggregator controls on what it receives, as at
a real site, and never reads the fleet's model.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from common.model.config import Case, Config
from common.model.fleet import HOME, TO_WORK
from common.model.sessions import SessionFleet, make_fleet
from common.model.station_report import Report
from common.wire.bus import (
    ROWS,
    BusConfig,
    Inbox,
    Keys,
    LivelinessWatch,
    ev_id_of,
    open_session,
    publisher,
    put,
    rows_on_own_keys,
    settle_heap,
    subscribe,
    undeclare_all,
    wait_alive,
)
from common.wire.columns import ChargeCommandColumns, f64_bytes, u8_bytes
from common.wire.guard import Rejections
from common.wire.messages import ChargeCommand, ChargeCommandBatch, Tick, pack
from common.wire.rows import CommandRows
from services.clock import Pacer, SimClock
from services.reference_feed.service import ReferencePublisher

SERVICE = "charger_sim"


def ev_ids(n: int) -> list[str]:
    """Ids in slot order; zero-padded so that sorting ids is sorting slots ("ties by id")."""
    width = max(5, len(str(n - 1)))
    return [f"ev-{i:0{width}d}" for i in range(n)]


@dataclass
class SimOptions:
    days: int
    speed: float = 0.0  # 0: lockstep as fast as possible; X: lockstep paced at X× real time
    batch: bool = False  # one EVStatusColumns per step instead of one EVStatus per EV
    gateway_id: str = "sim"
    ack_timeout_s: float = 60.0  # an aggregator that is up but silent this long: the step runs on the fail-safe
    start_timeout_s: float = 60.0
    wait_for: tuple[str, ...] = ("aggregator",)
    absent_step_s: float = 0.0  # least wall time of a step without an aggregator (speed 0 would race ahead)
    # The case whose purchased curve the simulated site publishes (load, ramp); None: the config's case, and
    # none for pv.
    reference_case: Case | None = None
    sessions_out: Path | None = None  # a sessions replay: where its real-driver figures go (docs/design.md §9.6)


def plugged_drivers(rep: Report) -> list[str | None]:
    """The drivers of the report's EVs as the wire sends them: while plugged (the replay's user id), else null."""
    assert rep.driver_id is not None
    return [d if p else None for d, p in zip(rep.driver_id, rep.plugged.tolist(), strict=True)]


class Stations:
    """The fleet plus the commands in force at each EV's station."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.fleet = make_fleet(config)  # the commute or a sessions replay (fleet.source)
        self.n = self.fleet.n
        self.ids = ev_ids(self.n)
        self.index = {e: i for i, e in enumerate(self.ids)}
        self.clock = SimClock(config)
        self.cmd_on = np.zeros(self.n, dtype=bool)
        self.cmd_kw = np.zeros(self.n)  # the kW limit of the command in force (modulating stations follow it)
        self.cmd_until = np.full(self.n, -np.inf)
        self.rejected = Rejections()
        self._cmd_ids: tuple[list[str], np.ndarray] | None = None
        self._home_ids = np.array(["home-" + e for e in self.ids], dtype=object)
        self._work_ids = np.array(["work-" + e for e in self.ids], dtype=object)
        if isinstance(self.fleet, SessionFleet):  # a replay's stations are the file's: their ids are what they report
            self._home_ids = self._work_ids = np.array(self.fleet.replay.stations, dtype=object)
        self._station_ids: tuple[np.ndarray, list[str]] | None = None

    def apply(self, cmd: ChargeCommand, source: str = "") -> bool:
        i = self.index.get(cmd.ev_id)
        if i is None:
            self.rejected.add("unknown_ev", source=source, detail=f"a command for {cmd.ev_id}")
            return False
        # On/off chargers: any positive power is "charge" (at the charger's power); modulating ones follow it.
        self.cmd_on[i] = cmd.power_kw > 0
        self.cmd_kw[i] = cmd.power_kw
        self.cmd_until[i] = cmd.valid_until
        return True

    def apply_rows(self, rows: CommandRows) -> None:
        """Per-EV commands drained together: `apply` of each row, vectorised (a later row of an EV wins)."""
        get = self.index.get
        idx = np.array([get(e, -1) for e in rows.ev_id], dtype=np.int64)
        known = idx >= 0
        if not known.all():
            for i in np.flatnonzero(~known).tolist():
                self.rejected.add("unknown_ev", source=rows.keys[i], detail=f"a command for {rows.ev_id[i]}")
        sel = np.flatnonzero(known)
        _, first = np.unique(idx[sel][::-1], return_index=True)  # the last row of each EV
        sel = sel[sel.size - 1 - first]
        i, kw = idx[sel], rows.power_kw[sel]
        self.cmd_on[i] = kw > 0
        self.cmd_kw[i] = kw
        self.cmd_until[i] = rows.valid_until[sel]

    def apply_columns(self, msg: ChargeCommandColumns, source: str = "") -> int:
        """A columnar command batch, vectorised; returns how many commands it carried."""
        ids = msg.ev_id
        if self._cmd_ids is None or self._cmd_ids[0] != ids:
            idx = np.array([self.index.get(e, -1) for e in ids], dtype=np.int64)
            self._cmd_ids = (list(ids), idx)
        idx = self._cmd_ids[1]
        known = idx >= 0
        if not known.all():
            self.rejected.add("unknown_ev", int(np.count_nonzero(~known)), source,
                              f"commands for EVs we do not have, e.g. {ids[int(np.argmin(known))]}")
        kw = msg.column("power_kw")[known]
        self.cmd_on[idx[known]] = kw > 0
        self.cmd_kw[idx[known]] = kw
        self.cmd_until[idx[known]] = msg.column("valid_until")[known]
        return len(ids)

    def status_columns(self, seq: int, gateway_id: str) -> dict:
        """Every EV's status now as one `EVStatusColumns` field map (no per-EV work but the station ids)."""
        f = self.fleet
        rep = f.report()
        home = (f.location == HOME) | (f.location == TO_WORK)
        if self._station_ids is None or not np.array_equal(self._station_ids[0], home):
            self._station_ids = (home.copy(), np.where(home, self._home_ids, self._work_ids).tolist())
        plugged = rep.plugged
        return {
            "v": 1, "seq": seq, "time": self.clock.epoch(f.now), "gateway_id": gateway_id, "ev_id": self.ids,
            "station_id": self._station_ids[1], "plugged": u8_bytes(plugged),
            "departure": f64_bytes(np.where(plugged, self.clock.epoch_s + rep.departure_min * 60.0, np.nan)),
            "energy_needed_kwh": f64_bytes(rep.energy_needed_kwh),
            "energy_to_full_kwh": f64_bytes(rep.energy_to_full_kwh),
            "power_kw": f64_bytes(f.power_kw), "max_power_kw": f64_bytes(rep.max_power_kw),
            "min_power_kw": f64_bytes(rep.min_power_kw), "modulating": u8_bytes(rep.modulating),
            "soc": f64_bytes(np.where(plugged, rep.soc, np.nan)),
        } | ({} if rep.driver_id is None else {"driver_id": plugged_drivers(rep)})

    def status_fields(self, seq0: int) -> list[dict]:
        """Every EV's status now, as field maps (built column-wise: 10,000 EVs per step)."""
        f = self.fleet
        rep = f.report()
        now = self.clock.epoch(f.now)
        plugged = rep.plugged.tolist()
        dep = (self.clock.epoch_s + rep.departure_min * 60.0).tolist()
        station = np.where((f.location == HOME) | (f.location == TO_WORK), self._home_ids, self._work_ids).tolist()
        needed, full = rep.energy_needed_kwh.tolist(), rep.energy_to_full_kwh.tolist()
        power, pmax, soc = f.power_kw.tolist(), rep.max_power_kw.tolist(), rep.soc.tolist()
        pmin, modulating = rep.min_power_kw.tolist(), rep.modulating.tolist()
        drivers = plugged_drivers(rep) if rep.driver_id is not None else [None] * self.n
        out = []
        for i, ev in enumerate(self.ids):
            p = plugged[i]
            out.append({
                "v": 1, "seq": seq0 + i, "time": now, "ev_id": ev, "station_id": station[i], "plugged": p,
                "departure": dep[i] if p else None, "energy_needed_kwh": needed[i], "energy_to_full_kwh": full[i],
                "power_kw": power[i], "max_power_kw": pmax[i], "min_power_kw": pmin[i], "modulating": modulating[i],
                "soc": soc[i] if p and soc[i] == soc[i] else None,  # NaN: a station that cannot read it
                "driver_id": drivers[i],
            })
        return out

    def charge(self) -> float:
        """One step under the commands in force; no valid command → full power (fail-safe)."""
        now = self.clock.epoch(self.fleet.now)
        valid = self.cmd_until > now
        on = np.where(valid, self.cmd_on, True)
        if self.fleet.modulating.any():
            kw = self.fleet.charge(on, np.where(valid, self.cmd_kw, self.fleet.max_power_kw))
        else:
            kw = self.fleet.charge(on)
        self.fleet.tick()
        return kw

    def finish(self, days: int, out_dir: Path | None, stats: dict) -> None:
        """At the run's end: the sessions files (a replay) and the refusals into `stats`."""
        self.write_sessions(days, out_dir)
        stats["rejected"] = self.rejected.snapshot()

    def write_sessions(self, days: int, out_dir: Path | None) -> None:
        """A sessions replay: the real-driver figures of the run into `out_dir` (`sessions.csv`, `sessions.json`)."""
        if out_dir is not None and isinstance(self.fleet, SessionFleet):
            from common.sim.sessions_files import write_sessions_files

            write_sessions_files(self.fleet, self.config, days, out_dir)


def publish_per_ev(session, keys: Keys, st: Stations, seq: int, last: LastStatuses) -> tuple[int, int]:
    """Every EV's status on its own key (the per-EV path), kept whole for the queryable: (next seq, statuses)."""
    fields = st.status_fields(seq)
    items = [(keys.status(f["ev_id"]), pack(f)) for f in fields]
    last.items = items
    for key, payload in items:
        put(session, key, payload)
    return seq + len(fields), len(items)


class LastStatuses:
    """What was last published, for the queryable: (key, payload) pairs, swapped whole each step."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []

    def on_query(self, query: zenoh.Query) -> None:
        sel = zenoh.KeyExpr(str(query.key_expr))
        for key, payload in self.items:  # one reference read: the list of one step
            if sel.intersects(zenoh.KeyExpr(key)):
                query.reply(key, payload)


def run_charger_sim(config: Config, bus: BusConfig, opts: SimOptions,
                    on_step: Callable[[int, int], None] | None = None,
                    probe: Callable[[int, float, float], None] | None = None) -> dict:
    """Simulate `opts.days` days over the bus in lockstep; return counters for the caller.

    `probe(k, tick_sent, ack_received)` gets the lockstep round trip of every step (benchmarks)."""
    st = Stations(config)
    keys = Keys(bus.site)
    total = config.time.calendar().day_start_step(opts.days)  # steps of `days` local days (DST: 23 or 25 h)
    pacer = Pacer(config.time.sim_step_min * 60.0, opts.speed)
    inbox = Inbox("charger_sim", rejected=st.rejected, step_s=config.time.sim_step_min * 60.0,
                  skew_s=config.clock_skew_s())
    last = LastStatuses()
    case = opts.reference_case if opts.reference_case is not None else config.case
    seq = 0
    stats = {"statuses": 0, "commands": 0, "steps": 0, "orphan_steps": 0, "ack_lost": 0, "departures": 0,
             "deadline_misses": 0, "shortfall_kwh": 0.0}
    with open_session(bus) as session:
        subs = [
            subscribe(session, keys.all_cmd, inbox, ChargeCommand, "cmd", bulk=True),
            subscribe(session, keys.gateway_cmd(opts.gateway_id), inbox, (ChargeCommandBatch, ChargeCommandColumns),
                      "batch"),
            subscribe(session, keys.ack, inbox, Tick, "ack"),
        ]
        queryable = session.declare_queryable(
            keys.gateway_status(opts.gateway_id) if opts.batch else keys.all_status, last.on_query)
        # The steady streams as declared publishers, before our tokens (common.wire.bus): the tick,
        # and in batch mode the one status batch per step. Per-EV statuses go by `put`.
        clock_pub = publisher(session, keys.clock)
        status_pub = publisher(session, keys.gateway_status(opts.gateway_id)) if opts.batch else None
        agg = LivelinessWatch(session, keys.alive("aggregator"))
        reference = ReferencePublisher(session, keys) if case is not Case.pv else None
        tokens = [session.liveliness().declare_token(keys.alive(SERVICE)),
                  session.liveliness().declare_token(keys.station_alive(opts.gateway_id))]
        try:
            wait_alive(session, keys, list(opts.wait_for), opts.start_timeout_s)
            if "aggregator" in opts.wait_for:  # our own watch must have seen it too, or step 0 runs without it
                deadline = time.monotonic() + opts.start_timeout_s
                while not agg.alive("aggregator") and time.monotonic() < deadline:
                    time.sleep(0.01)
            if reference is not None:  # the purchased curve of the run's days and the two after (the look-ahead)
                from common.sim.simulator import REFERENCE_DAYS_AHEAD, simulated_reference

                reference.publish(*simulated_reference(config, case, 0, opts.days + REFERENCE_DAYS_AHEAD),
                                  now_s=st.clock.step_epoch(0))
            latencies: list[float] = []  # tick out → ack in, seconds, of every acked step
            settle_heap()
            for k in range(total + 1):
                departed, _ = st.fleet.advance_events()
                stats["departures"] += departed.count
                stats["deadline_misses"] += departed.misses
                stats["shortfall_kwh"] += departed.shortfall_kwh
                if status_pub is not None:
                    payload = pack(st.status_columns(seq, opts.gateway_id))
                    last.items = [(keys.gateway_status(opts.gateway_id), payload)]
                    status_pub.put(payload)
                    seq += 1
                    n_status = 1
                else:
                    seq, n_status = publish_per_ev(session, keys, st, seq, last)
                stats["statuses"] += st.n
                tick = Tick(seq=seq, time=st.clock.step_epoch(k), step=k, end=k == total, departures=departed.count,
                            deadline_misses=departed.misses, shortfall_kwh=departed.shortfall_kwh,
                            statuses=n_status)
                seq += 1
                _drain(inbox, st)  # late commands of a step we did not wait for: applied, not counted
                # Decided as the tick goes out: an aggregator whose token is up now has subscribed
                # before it (zenoh keeps a session's declarations in order), and our clock publisher
                # heard of that subscription before we saw the token (bus.py), so it will see this tick.
                present = agg.alive("aggregator")
                clock_pub.put(tick)
                t_tick = time.perf_counter()
                if k == total:
                    break
                acked = _await_ack(inbox, st, agg, k, opts.ack_timeout_s) if present else None
                inbox.new_window(st.clock.step_epoch(k))
                if acked is None:  # no aggregator: this step runs on the fail-safe
                    stats["orphan_steps"] += 1
                    stats["ack_lost"] += present  # it went away (or went silent) during the step
                    if opts.absent_step_s > 0:
                        time.sleep(opts.absent_step_s)
                else:
                    stats["commands"] += acked
                    latencies.append(time.perf_counter() - t_tick)
                if probe is not None:
                    probe(k, t_tick, time.perf_counter())
                pacer.wait(k + 1)
                st.charge()
                stats["steps"] += 1
                if on_step is not None:
                    on_step(k, total)
        finally:
            undeclare_all(tokens, agg, clock_pub, reference, status_pub, queryable, subs)
    st.finish(opts.days, opts.sessions_out, stats)
    stats["accepted"] = inbox.accepted
    if latencies:
        ms = np.asarray(latencies) * 1000.0
        stats["ack_ms"] = {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
                           "max": float(ms.max())}
    return stats


def _await_ack(inbox: Inbox, st: Stations, agg: LivelinessWatch, k: int, timeout_s: float) -> int | None:
    """Apply commands until the aggregator's ack of step `k` and all it counts have arrived.

    Returns the commands acked; None when the aggregator went away or stayed silent for `timeout_s`
    — the caller runs the step on the fail-safe. Commands of earlier steps still arriving (a step
    it did not wait for) were applied before the tick (`_drain`), so they are not counted here.
    """
    acked: int | None = None
    received = 0
    deadline = time.monotonic() + timeout_s
    while acked is None or received < acked:
        left = deadline - time.monotonic()
        if left <= 0 or (acked is None and not agg.alive("aggregator")):
            if acked is None and not agg.alive("aggregator"):
                _drain(inbox, st)  # what it sent before it died still applies
            return None
        try:
            tag, key, msg = inbox.get(timeout=min(left, 0.2))
        except queue.Empty:
            continue
        if tag == "ack":
            if msg.step == k:
                acked = msg.commands or 0
        else:
            received += _apply(st, tag, key, msg)
    return acked


def _apply(st: Stations, tag: str, key: str, msg: object) -> int:
    """Apply a command message (per EV, per-EV ones drained together, or a gateway batch); how many commands it
    counts for the ack."""
    if tag == "cmd" + ROWS:
        rows = rows_on_own_keys(msg, st.rejected, "a command for")  # type: ignore[arg-type]
        st.apply_rows(rows)  # type: ignore[arg-type]
        return len(rows)
    if tag == "cmd":
        if ev_id_of(key) != msg.ev_id:  # type: ignore[attr-defined] - a command on another EV's key: forged
            st.rejected.add("key_mismatch", source=key, detail=f"a command for {msg.ev_id}")  # type: ignore[attr-defined]
            return 0
        st.apply(msg, key)  # type: ignore[arg-type]
        return 1
    if isinstance(msg, ChargeCommandColumns):
        return st.apply_columns(msg, key)
    for c in msg.commands:  # type: ignore[attr-defined]
        st.apply(c, key)
    return len(msg.commands)  # type: ignore[attr-defined]


def _drain(inbox: Inbox, st: Stations) -> None:
    """Apply the commands already queued (acks are dropped: their step is over)."""
    while True:
        try:
            tag, key, msg = inbox.get_nowait()
        except queue.Empty:
            return
        if tag != "ack":
            _apply(st, tag, key, msg)
