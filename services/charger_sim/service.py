"""charger_sim: the simulated stations. Owns the fleet (the hidden truth), speaks only messages.

Every simulation step: apply the departures and arrivals due now, publish every EV's status (so a
plug-in or unplug is seen at once), publish the tick, wait (lockstep) for the aggregator's ack,
charge under the commands in force, advance. An EV whose command has expired or never came
charges at full power: the fail-safe of DESIGN.md §8.

The order of calls on `Fleet` is FleetSim's (events → report → decide → charge → tick), so the
trajectory is the in-process one.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from common.bus import BusConfig, BusTimeoutError, Inbox, Keys, ev_id_of, open_session, put, subscribe, wait_alive
from common.config import Config
from common.fleet import HOME, TO_WORK, Fleet
from common.messages import ChargeCommand, ChargeCommandBatch, ChargeCommandColumns, Tick, f64_bytes, pack, u8_bytes
from services.clock import Pacer, SimClock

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
    ack_timeout_s: float = 60.0
    start_timeout_s: float = 60.0
    wait_for: tuple[str, ...] = ("aggregator",)


class Stations:
    """The fleet plus the commands in force at each EV's station."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.fleet = Fleet(config)
        self.n = self.fleet.n
        self.ids = ev_ids(self.n)
        self.index = {e: i for i, e in enumerate(self.ids)}
        self.clock = SimClock(config)
        self.cmd_on = np.zeros(self.n, dtype=bool)
        self.cmd_until = np.full(self.n, -np.inf)
        self.rejected: dict[str, int] = {}
        self._cmd_ids: tuple[list[str], np.ndarray] | None = None
        self._home_ids = np.array(["home-" + e for e in self.ids], dtype=object)
        self._work_ids = np.array(["work-" + e for e in self.ids], dtype=object)
        self._station_ids: tuple[np.ndarray, list[str]] | None = None

    def apply(self, cmd: ChargeCommand) -> bool:
        i = self.index.get(cmd.ev_id)
        if i is None:
            self.rejected["unknown_ev"] = self.rejected.get("unknown_ev", 0) + 1
            return False
        # On/off chargers: any positive power is "charge" (at the charger's power).
        self.cmd_on[i] = cmd.power_kw > 0
        self.cmd_until[i] = cmd.valid_until
        return True

    def apply_columns(self, msg: ChargeCommandColumns) -> int:
        """A columnar command batch, vectorised; returns how many commands it carried."""
        ids = msg.ev_id
        if self._cmd_ids is None or self._cmd_ids[0] != ids:
            idx = np.array([self.index.get(e, -1) for e in ids], dtype=np.int64)
            self._cmd_ids = (list(ids), idx)
        idx = self._cmd_ids[1]
        known = idx >= 0
        if not known.all():
            self.rejected["unknown_ev"] = self.rejected.get("unknown_ev", 0) + int(np.count_nonzero(~known))
        self.cmd_on[idx[known]] = msg.column("power_kw")[known] > 0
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
            "soc": f64_bytes(np.where(plugged, rep.soc, np.nan)),
        }

    def status_fields(self, seq0: int) -> list[dict]:
        """Every EV's status now, as field maps (built column-wise: 10,000 EVs per step)."""
        f = self.fleet
        rep = f.report()
        now = self.clock.epoch(f.now)
        plugged = rep.plugged.tolist()
        dep = (self.clock.epoch_s + rep.departure_min * 60.0).tolist()
        station = np.where((f.location == HOME) | (f.location == TO_WORK), "home-", "work-").tolist()
        needed, full = rep.energy_needed_kwh.tolist(), rep.energy_to_full_kwh.tolist()
        power, pmax, soc = f.power_kw.tolist(), rep.max_power_kw.tolist(), rep.soc.tolist()
        out = []
        for i, ev in enumerate(self.ids):
            p = plugged[i]
            out.append({
                "v": 1, "seq": seq0 + i, "time": now, "ev_id": ev, "station_id": station[i] + ev, "plugged": p,
                "departure": dep[i] if p else None, "energy_needed_kwh": needed[i], "energy_to_full_kwh": full[i],
                "power_kw": power[i], "max_power_kw": pmax[i], "soc": soc[i] if p else None,
            })
        return out

    def charge(self) -> float:
        """One step under the commands in force; no valid command → full power (fail-safe)."""
        now = self.clock.epoch(self.fleet.now)
        on = np.where(self.cmd_until > now, self.cmd_on, True)
        kw = self.fleet.charge(on)
        self.fleet.tick()
        return kw


def run_charger_sim(config: Config, bus: BusConfig, opts: SimOptions,
                    on_step: Callable[[int, int], None] | None = None,
                    probe: Callable[[int, float, float], None] | None = None) -> dict:
    """Simulate `opts.days` days over the bus in lockstep; return counters for the caller.

    `probe(k, tick_sent, ack_received)` gets the lockstep round trip of every step (benchmarks)."""
    st = Stations(config)
    keys = Keys(bus.site)
    spd = config.time.steps_per_day
    total = opts.days * spd
    pacer = Pacer(config.time.sim_step_min * 60.0, opts.speed)
    inbox = Inbox()
    seq = 0
    stats = {"statuses": 0, "commands": 0, "steps": 0}
    with open_session(bus) as session:
        subs = [
            subscribe(session, keys.all_cmd, inbox, ChargeCommand, "cmd"),
            subscribe(session, keys.gateway_cmd(opts.gateway_id), inbox, (ChargeCommandBatch, ChargeCommandColumns),
                      "batch"),
            subscribe(session, keys.ack, inbox, Tick, "ack"),
        ]
        token = session.liveliness().declare_token(keys.alive(SERVICE))
        try:
            wait_alive(session, keys, list(opts.wait_for), opts.start_timeout_s)
            status_pub = session.declare_publisher(
                keys.gateway_status(opts.gateway_id), congestion_control=zenoh.CongestionControl.BLOCK
            ) if opts.batch else None
            received = 0  # commands applied since the last ack
            for k in range(total + 1):
                departed, _ = st.fleet.advance_events()
                if opts.batch:
                    status_pub.put(pack(st.status_columns(seq, opts.gateway_id)))
                    seq += 1
                    n_status = 1
                else:
                    fields = st.status_fields(seq)
                    seq += len(fields)
                    for f in fields:
                        put(session, keys.status(f["ev_id"]), pack(f))
                    n_status = len(fields)
                stats["statuses"] += st.n
                tick = Tick(seq=seq, time=st.clock.step_epoch(k), step=k, end=k == total, departures=departed.count,
                            deadline_misses=departed.misses, shortfall_kwh=departed.shortfall_kwh,
                            statuses=n_status)
                seq += 1
                put(session, keys.clock, tick)
                t_tick = time.perf_counter()
                if k == total:
                    break
                # Lockstep: the step's commands (counted by the ack) before charging.
                acked: int | None = None
                deadline = time.monotonic() + opts.ack_timeout_s
                while acked is None or received < acked:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise BusTimeoutError(f"no ack from the aggregator for step {k} in {opts.ack_timeout_s:g} s")
                    try:
                        tag, key, msg = inbox.get(timeout=left)
                    except queue.Empty:
                        continue
                    if tag == "cmd":
                        if ev_id_of(key) != msg.ev_id:
                            st.rejected["key_mismatch"] = st.rejected.get("key_mismatch", 0) + 1
                        st.apply(msg)
                        received += 1  # counted even if rejected, as the ack counts what was sent
                    elif tag == "batch" and isinstance(msg, ChargeCommandColumns):
                        received += st.apply_columns(msg)
                    elif tag == "batch":
                        for c in msg.commands:
                            st.apply(c)
                        received += len(msg.commands)
                    elif tag == "ack" and msg.step == k:
                        acked = msg.commands or 0
                received -= acked
                stats["commands"] += acked
                if probe is not None:
                    probe(k, t_tick, time.perf_counter())
                pacer.wait(k + 1)
                st.charge()
                stats["steps"] += 1
                if on_step is not None:
                    on_step(k, total)
        finally:
            token.undeclare()
            for s in subs:
                s.undeclare()
    stats["rejected"] = dict(st.rejected) | inbox.rejected
    return stats
