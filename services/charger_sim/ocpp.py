"""`evfleet charger-sim --protocol ocpp|ocpp16`: the simulated fleet as OCPP 2.0.1 (or 1.6J) charging stations.

The physics is charger_sim's (`Stations`: the same `Fleet`, the same call order), but each EV's two
stations (`home-<ev>`, `work-<ev>`, one EVSE each) are `ocpp` ChargePoints with a WebSocket each to the
gateway (`evfleet ocpp-gateway`), and the commands reach them as SetChargingProfiles. Per step k:

1. events (departures, arrivals) → for every station with news its OCPP messages, stamped with the step's
   simulated time, each answered by the gateway before the next: an arrival is StatusNotification
   Occupied, TransactionEvent Started (CablePluggedIn, the id token of
   `ocpp_station.id_token`: the EV's own, or a replay's driver) and NotifyEVChargingNeeds
   (departure, energy, the EV's max power: ISO 15118); a plugged EV a TransactionEvent Updated
   (MeterValuePeriodic: Power.Active.Import, Energy.Active.Import.Register, SoC); a departure
   TransactionEvent Ended (EVDeparted) and StatusNotification Available;
2. `Tick(k, statuses=1)`: the gateway answers the tick with its one batch of the step;
3. wait for the gateway's ack of step k (`clock/ack/<gateway_id>`, after every SetChargingProfile of
   the step was answered), then charge: a valid TxProfile's limit, else the TxDefaultProfile's (the
   fail-safe, full power unless the gateway set less).

The stations check every profile as a conformant OCPP 2.0.1 station does (docs/ocpp.md; K01's rules)
and refuse one that breaks them; `profiles_rejected` counts those. With `exact` (the default) they also
send the evfleet customData extension (services/ocpp_gateway/site.py) so that the aggregator sees the
simulator's numbers to the bit; without it, only what OCPP's standard fields carry.

OCPP 1.6J (`version` "1.6", `ocpp16.py`): the same fleet and steps with 1.6's messages (StartTransaction,
MeterValues, StopTransaction, StatusNotification, the extension over DataTransfer) and 1.6's profile rules.
Either version can be told to misbehave (`OcppSimOptions`): stations that take only amperes (1.6), that
ignore every limit (`not_following`: firmware that charges at full power whatever it holds), or whose car
stops taking power at `CAR_LIMIT_SOC` (`not_drawing`: SuspendedEV while the driver's target is higher).
What each station says of itself is its `state` after a step: Charging, SuspendedEV (offered, not taken) or
SuspendedEVSE (nothing offered).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import websockets
import zenoh
from ocpp.routing import on
from ocpp.v201 import ChargePoint, call, call_result
from ocpp.v201.enums import Action
from websockets.asyncio.client import connect

from common.model.config import Case, Config
from common.model.fleet import HOME, TO_WORK
from common.wire.bus import BusConfig, Inbox, Keys, LivelinessWatch, open_session, publisher, wait_alive
from common.wire.messages import Tick
from services.charger_sim.ocpp16 import Messages16, SimStation16
from services.charger_sim.ocpp_station import (
    CAR_LIMIT_SOC,
    Messages,
    Msg,
    SimHolds,
    id_token,
    schedule_kw,
    soc_of,
)
from services.charger_sim.service import SERVICE, SimOptions, Stations
from services.ocpp_gateway.service import SUBPROTOCOL, SUBPROTOCOL_16, quiet_ocpp_logging, relay_ack_key
from services.ocpp_gateway.site import VENDOR, format_time, parse_time
from services.reference_feed.service import ReferencePublisher


@dataclass
class OcppSimOptions:
    gateway_url: str = "ws://127.0.0.1:9000"
    gateway_id: str = "ocpp"
    exact: bool = True  # the evfleet extension (the simulator's numbers to the bit)
    connect_timeout_s: float = 60.0
    headers: Callable[[str], dict[str, str]] | None = None  # per station id (basic auth)
    version: str = "2.0.1"  # or "1.6"
    a_only: int = 0  # 1.6: the stations of the first N EVs take only A (ChargingScheduleAllowedChargingRateUnit)
    not_following: int = 0  # the stations of the last N EVs ignore every limit
    not_drawing: int = 0  # the N EVs before those: their car stops taking power at CAR_LIMIT_SOC

    def misfits(self, n: int) -> tuple[frozenset[int], frozenset[int], frozenset[int]]:
        """(A-only, not following, not drawing) EV indices; ValueError when they do not fit the fleet."""
        if min(self.a_only, self.not_following, self.not_drawing) < 0:
            raise ValueError("a count of misbehaving stations is negative")
        if self.a_only > n or self.not_following + self.not_drawing > n:
            raise ValueError(f"{self.a_only} A-only, {self.not_following} not following and {self.not_drawing} "
                             f"not drawing do not fit {n} EVs (the last two are disjoint)")
        if self.a_only and self.version != "1.6":
            raise ValueError("A-only stations are OCPP 1.6's (a 2.0.1 station's unit is the gateway's rate_unit)")
        deaf = frozenset(range(n - self.not_following, n))
        return frozenset(range(self.a_only)), deaf, frozenset(range(n - self.not_following - self.not_drawing,
                                                                    n - self.not_following))


class SimStation(SimHolds, ChargePoint):
    """One simulated OCPP 2.0.1 station with one EVSE: it keeps the profiles a conformant station keeps."""

    def __init__(self, station_id: str, ws: websockets.ClientConnection, owner: OcppFleet) -> None:
        ChargePoint.__init__(self, station_id, ws, response_timeout=60)
        self._hold_init(owner)

    @on(Action.set_charging_profile)
    def on_set_profile(self, evse_id: int, charging_profile: dict, **_: object) -> call_result.SetChargingProfile:
        reason = self._check(evse_id, charging_profile)
        if reason is not None:
            self.owner.rejected_profiles.append((self.id, reason))
            return call_result.SetChargingProfile(status="Rejected", status_info={"reason_code": reason[:20]})
        p = charging_profile
        sched = p["charging_schedule"][0]
        kw = schedule_kw(sched)
        if p["charging_profile_purpose"] == "TxDefaultProfile":
            self.default_kw = kw
        else:
            until = parse_time(p["valid_to"]) if "valid_to" in p else math.inf
            self.tx_profile = (int(p["id"]), kw, until)
        self.owner.profiles += 1
        return call_result.SetChargingProfile(status="Accepted")

    def _check(self, evse_id: int, p: dict) -> str | None:
        """The K01 rules a real station enforces (shared/notes/ocpp.md); the reason it refuses, or None."""
        purpose = p.get("charging_profile_purpose")
        if purpose == "ChargingStationExternalConstraints":
            return "K01.FR.22"
        if purpose == "TxProfile":
            if evse_id <= 0:
                return "K01.FR.16"
            if p.get("transaction_id") is None:
                return "K01.FR.03"
            if p["transaction_id"] != self.tx:
                return "K01.FR.09"
            old = self.tx_profile
            if old is not None and old[0] != p.get("id") and old[2] > self.owner.now and \
                    p.get("stack_level") == 0:
                return "K01.FR.06"
        elif purpose != "TxDefaultProfile":
            return "purpose"
        kind = p.get("charging_profile_kind")
        if kind in ("Absolute", "Recurring") and "start_schedule" not in p:
            return "K01.FR.40"
        if kind == "Relative" and "start_schedule" in p:
            return "K01.FR.41"
        for sched in p.get("charging_schedule", []):
            periods = sched.get("charging_schedule_period", [])
            if not periods or periods[0].get("start_period") != 0:
                return "K01.FR.31"
            starts = [q.get("start_period") for q in periods]
            if starts != sorted(set(starts)):
                return "K01.FR.35"
            if sched.get("charging_rate_unit") not in ("W", "A"):
                return "unit"
            for q in periods:
                if round(float(q["limit"]), 1) != float(q["limit"]):
                    return "limit decimals"
        return None


class OcppFleet:
    """The two stations of every EV and what each says at a step (OCPP 2.0.1, or 1.6 with `opts.version`)."""

    def __init__(self, st: Stations, opts: OcppSimOptions) -> None:
        self.st, self.opts = st, opts
        self.stations: dict[str, SimHolds] = {}
        self.at: list[SimHolds | None] = [None] * st.n  # the station each EV is plugged into
        self.rejected_profiles: list[tuple[str, str]] = []
        self.profiles = 0
        self.calls = 0
        self.now = 0.0
        self._tasks: list[asyncio.Task] = []
        self.a_only, self.deaf, self.not_drawing = opts.misfits(st.n)
        if opts.version == "1.6":
            self.make_station: Callable[[str, object], SimHolds] = lambda sid, ws: SimStation16(sid, ws, self)
            self.say: Messages = Messages16(self)
            self.subprotocol = SUBPROTOCOL_16
        else:
            self.make_station = lambda sid, ws: SimStation(sid, ws, self)
            self.say = Messages201(self)
            self.subprotocol = SUBPROTOCOL

    def station_ids(self) -> list[str]:
        return [p + e for e in self.st.ids for p in ("home-", "work-")]

    def add_station(self, sid: str, ws: object) -> SimHolds:
        """A station of the fleet (`ws` None: no socket, the calls handed over directly, as in tests)."""
        cp = self.make_station(sid, ws)
        i = self.st.index[sid.split("-", 1)[1]]
        cp.a_only, cp.deaf = i in self.a_only, i in self.deaf
        self.stations[sid] = cp
        return cp

    async def connect_all(self) -> None:
        async def one(sid: str) -> None:
            headers = self.opts.headers(sid) if self.opts.headers is not None else None
            deadline = time.monotonic() + self.opts.connect_timeout_s
            while True:
                try:
                    ws = await connect(f"{self.opts.gateway_url.rstrip('/')}/{sid}", subprotocols=[self.subprotocol],
                                       additional_headers=headers, max_size=1 << 20, ping_interval=None,
                                       compression=None, open_timeout=10)
                    break
                except (OSError, websockets.InvalidHandshake, TimeoutError):
                    if time.monotonic() > deadline:
                        raise
                    await asyncio.sleep(0.2)
            cp = self.add_station(sid, ws)
            self._tasks.append(asyncio.ensure_future(self._serve(cp)))
            await self._call(cp, self.say.boot())

        for start in range(0, len(self.station_ids()), 200):  # not every handshake at once
            await asyncio.gather(*(one(s) for s in self.station_ids()[start:start + 200]))

    async def _serve(self, cp: SimHolds) -> None:
        with contextlib.suppress(websockets.ConnectionClosed):
            await cp.start()  # type: ignore[attr-defined]

    async def close(self) -> None:
        for cp in self.stations.values():
            await cp._connection.close()  # type: ignore[attr-defined]
        for t in self._tasks:
            t.cancel()

    async def _call(self, cp: SimHolds, payload: object) -> object:
        self.calls += 1
        res = await cp.call(payload, suppress=False)  # type: ignore[attr-defined]
        return res

    # -- a step's messages -------------------------------------------------------------------------

    def takes(self, i: int) -> bool:
        """Whether EV i's car takes power now (a not-drawing car at its own limit does not; nor a full one)."""
        soc = float(self.st.fleet.soc[i])  # NaN where the battery is unknown (a sessions replay): it takes
        return not soc >= 1.0 and not (i in self.not_drawing and soc >= CAR_LIMIT_SOC)

    async def report(self) -> int:
        """Every station's OCPP messages of this step (stations at once, each in order); how many calls."""
        before = self.calls
        await asyncio.gather(*(self._send_in_order(msgs) for msgs in self.messages()))
        return self.calls - before

    def messages(self) -> list[list[Msg]]:
        """This step's OCPP calls, one list per station that has news (in the order it sends them)."""
        st, f = self.st, self.st.fleet
        rep = f.report()
        now = st.clock.epoch(f.now)
        self.now = now
        ts = format_time(now)
        home = (f.location == HOME) | (f.location == TO_WORK)
        jobs = []
        for i in range(st.n):
            ev = st.ids[i]
            plugged = bool(rep.plugged[i])
            where = self.stations[("home-" if home[i] else "work-") + ev] if plugged else None
            old = self.at[i]
            msgs: list[Msg] = []
            if old is not None and old is not where:
                msgs += self.say.departure(old, i, rep, ts)
            if where is not None and where is not old:
                msgs += self.say.arrival(where, i, rep, ts, now)
            elif where is not None:
                msgs += self.say.update(where, i, rep, ts, now)
            self.at[i] = where
            if msgs:
                jobs.append(msgs)
        return jobs

    async def _send_in_order(self, msgs: list[Msg]) -> None:
        for m in msgs:
            res = await self._call(m.cp, m.payload() if callable(m.payload) else m.payload)
            if m.then is not None:
                m.then(res)

    def ext(self, rep, i: int, full: bool = False) -> dict | None:
        """The evfleet extension's numbers of EV i (snake_case), or None without `exact`."""
        if not self.opts.exact:
            return None
        ext = {"vendor_id": VENDOR, "energy_needed_kwh": float(rep.energy_needed_kwh[i])}
        if rep.plugged[i]:
            ext["energy_to_full_kwh"] = float(rep.energy_to_full_kwh[i])
        if full:
            ext |= {"max_power_kw": float(rep.max_power_kw[i]), "min_power_kw": float(rep.min_power_kw[i]),
                    "modulating": bool(rep.modulating[i])}
        return ext

    def departure_s(self, rep, i: int) -> float:
        return self.st.clock.epoch_s + float(rep.departure_min[i]) * 60.0

    # -- charging ----------------------------------------------------------------------------------

    def charge(self) -> None:
        """One step under the profiles the stations hold (Stations.charge's arithmetic, for equal bits): a
        station that does not follow charges at full power, a car at its own limit takes nothing."""
        st, f = self.st, self.st.fleet
        now = st.clock.epoch(f.now)
        on = np.ones(st.n, dtype=bool)
        kw = f.max_power_kw.copy()
        for i, cp in enumerate(self.at):
            if cp is not None:
                go, limit = cp.limit(now)
                if cp.deaf:
                    go, limit = True, math.inf
                on[i] = go and (i not in self.not_drawing or self.takes(i))
                if math.isfinite(limit):
                    kw[i] = min(limit, kw[i]) if not f.modulating[i] else limit
        if f.modulating.any():
            f.charge(on, kw)
        else:
            f.charge(on)
        dt_h = st.config.time.sim_step_min / 60.0
        for i, cp in enumerate(self.at):
            if cp is not None:
                cp.register_kwh += float(f.power_kw[i]) * dt_h
        f.tick()


class Messages201(Messages):
    """OCPP 2.0.1: StatusNotification, TransactionEvent, NotifyEVChargingNeeds, with customData."""

    def boot(self) -> object:
        return call.BootNotification(charging_station={"model": "evfleet-sim", "vendor_name": "evfleet"},
                                     reason="PowerUp")

    def _meter(self, cp: SimHolds, ts: str, power_kw: float, soc: float | None) -> list[dict]:
        samples = [{"value": power_kw, "measurand": "Power.Active.Import", "unit_of_measure": {"unit": "kW"}},
                   {"value": cp.register_kwh, "measurand": "Energy.Active.Import.Register",
                    "unit_of_measure": {"unit": "kWh"}}]
        if soc is not None:
            samples.append({"value": soc * 100.0, "measurand": "SoC", "unit_of_measure": {"unit": "Percent"}})
        return [{"timestamp": ts, "sampled_value": samples}]

    def update(self, cp: SimHolds, i: int, rep, ts: str, now: float) -> list[Msg]:
        fl = self.fleet
        f = fl.st.fleet
        cp.seq_no += 1
        cp.state = cp.offer_state(now, fl.takes(i))
        return [Msg(cp, call.TransactionEvent(
            event_type="Updated", timestamp=ts, trigger_reason="MeterValuePeriodic", seq_no=cp.seq_no,
            transaction_info={"transaction_id": cp.tx, "charging_state": "Charging" if f.power_kw[i] > 0 else
                              ("SuspendedEV" if cp.state == "SuspendedEV" else "SuspendedEVSE")},
            meter_value=self._meter(cp, ts, float(f.power_kw[i]), soc_of(rep, i)), custom_data=fl.ext(rep, i)))]

    def arrival(self, cp: SimHolds, i: int, rep, ts: str, now: float) -> list[Msg]:
        fl = self.fleet
        cp.tx_count += 1
        cp.ev, cp.tx, cp.seq_no, cp.tx_profile = i, f"{cp.id}-{cp.tx_count}", 0, None  # type: ignore[attr-defined]
        need_wh = round(float(rep.energy_needed_kwh[i]) * 1000.0)
        soc = soc_of(rep, i)
        dc = {"ev_max_power": round(float(rep.max_power_kw[i]) * 1000.0), "energy_amount": need_wh,
              "ev_energy_capacity": round(float(np.broadcast_to(fl.st.fleet.capacity, (fl.st.n,))[i]) * 1000.0),
              "ev_max_current": 100, "ev_max_voltage": 400}
        if soc is not None:  # a recorded session's battery is unknown (docs/design.md §9.6)
            dc["state_of_charge"] = round(soc * 100.0)
        token = id_token(fl.st, rep, i, "2.0.1")
        return [
            Msg(cp, call.StatusNotification(timestamp=ts, connector_status="Occupied", evse_id=1, connector_id=1)),
            Msg(cp, call.TransactionEvent(
                event_type="Started", timestamp=ts, trigger_reason="CablePluggedIn", seq_no=0,
                transaction_info={"transaction_id": cp.tx, "charging_state": "EVConnected"},
                evse={"id": 1, "connector_id": 1}, id_token=None if token is None else {"id_token": token,
                                                                                      "type": "Local"},
                meter_value=self._meter(cp, ts, float(fl.st.fleet.power_kw[i]), soc),
                custom_data=fl.ext(rep, i, full=True))),
            # ISO 15118 needs; the simulated EVs send DC parameters, which carry power in W (AC ones carry
            # whole amperes: 5 kW would be 7 A).
            Msg(cp, call.NotifyEVChargingNeeds(
                evse_id=1, charging_needs={"requested_energy_transfer": "DC",
                                           "departure_time": format_time(fl.departure_s(rep, i)),
                                           "dc_charging_parameters": dc},
                custom_data=fl.ext(rep, i, full=True))),
        ]

    def departure(self, cp: SimHolds, i: int, rep, ts: str) -> list[Msg]:
        fl = self.fleet
        cp.seq_no += 1
        tx = cp.tx
        cp.ev, cp.tx, cp.tx_profile, cp.state = None, None, None, None  # a TxProfile ends with its transaction
        return [
            Msg(cp, call.TransactionEvent(
                event_type="Ended", timestamp=ts, trigger_reason="EVDeparted", seq_no=cp.seq_no,
                transaction_info={"transaction_id": tx, "charging_state": "Idle", "stopped_reason": "EVDisconnected"},
                meter_value=self._meter(cp, ts, float(fl.st.fleet.power_kw[i]), None), custom_data=fl.ext(rep, i))),
            Msg(cp, call.StatusNotification(timestamp=ts, connector_status="Available", evse_id=1, connector_id=1)),
        ]


def run_ocpp_stations(config: Config, bus: BusConfig, opts: SimOptions, ocpp: OcppSimOptions,
                      on_step: Callable[[int, int], None] | None = None,
                      probe: Callable[[int, float, float], None] | None = None) -> dict:
    """`run_charger_sim` with the stations on OCPP: the same lockstep, the commands through the gateway."""
    quiet_ocpp_logging()
    return asyncio.run(_run(config, bus, opts, ocpp, on_step, probe))


async def _run(config: Config, bus: BusConfig, opts: SimOptions, ocpp: OcppSimOptions,
               on_step: Callable[[int, int], None] | None,
               probe: Callable[[int, float, float], None] | None) -> dict:
    st = Stations(config)
    fleet = OcppFleet(st, ocpp)
    keys = Keys(bus.site)
    total = config.time.calendar().day_start_step(opts.days)
    step_s = config.time.sim_step_min * 60.0
    period = step_s / opts.speed if opts.speed > 0 else 0.0
    inbox = Inbox("charger_sim", rejected=st.rejected, step_s=step_s, skew_s=config.clock_skew_s())
    case = opts.reference_case if opts.reference_case is not None else config.case
    loop = asyncio.get_running_loop()
    acks: asyncio.Queue = asyncio.Queue()
    stats = {"statuses": 0, "commands": 0, "steps": 0, "orphan_steps": 0, "ack_lost": 0, "departures": 0,
             "deadline_misses": 0, "shortfall_kwh": 0.0, "ocpp_calls": 0}

    def on_ack(sample: zenoh.Sample) -> None:
        msg = inbox.admit(str(sample.key_expr), sample.payload.to_bytes(), Tick)
        if msg is not None:
            loop.call_soon_threadsafe(acks.put_nowait, msg)

    latencies: list[float] = []
    with open_session(bus) as session:
        sub = session.declare_subscriber(relay_ack_key(keys, ocpp.gateway_id), on_ack)
        clock_pub = publisher(session, keys.clock)
        watch = LivelinessWatch(session, keys.alive("*"))
        reference = ReferencePublisher(session, keys) if case is not Case.pv else None
        token = session.liveliness().declare_token(keys.alive(SERVICE))
        try:
            await fleet.connect_all()
            await asyncio.to_thread(wait_alive, session, keys, [*opts.wait_for, "ocpp_gateway"], opts.start_timeout_s)
            if reference is not None:
                from common.sim.simulator import REFERENCE_DAYS_AHEAD, simulated_reference

                reference.publish(*simulated_reference(config, case, 0, opts.days + REFERENCE_DAYS_AHEAD),
                                  now_s=st.clock.step_epoch(0))
            t0 = time.monotonic()
            for k in range(total + 1):
                departed, _ = st.fleet.advance_events()
                stats["departures"] += departed.count
                stats["deadline_misses"] += departed.misses
                stats["shortfall_kwh"] += departed.shortfall_kwh
                stats["ocpp_calls"] += await fleet.report()
                stats["statuses"] += st.n
                tick = Tick(seq=k + 1, time=st.clock.step_epoch(k), step=k, end=k == total, departures=departed.count,
                            deadline_misses=departed.misses, shortfall_kwh=departed.shortfall_kwh, statuses=1)
                present = watch.alive("aggregator") and watch.alive("ocpp_gateway")
                clock_pub.put(tick)
                t_tick = time.perf_counter()
                if k == total:
                    break
                acked = await _await_ack(acks, watch, k, opts.ack_timeout_s) if present else None
                inbox.new_window(st.clock.step_epoch(k))
                if acked is None:
                    stats["orphan_steps"] += 1
                    stats["ack_lost"] += present
                    if opts.absent_step_s > 0:
                        await asyncio.sleep(opts.absent_step_s)
                else:
                    stats["commands"] += acked
                    latencies.append(time.perf_counter() - t_tick)
                if probe is not None:
                    probe(k, t_tick, time.perf_counter())
                if period > 0:
                    await asyncio.sleep(max(0.0, t0 + (k + 1) * period - time.monotonic()))
                fleet.charge()
                stats["steps"] += 1
                if on_step is not None:
                    on_step(k, total)
        finally:
            await fleet.close()
            token.undeclare()
            watch.undeclare()
            clock_pub.undeclare()
            if reference is not None:
                reference.undeclare()
            sub.undeclare()
    st.write_sessions(opts.days, opts.sessions_out)
    stats["rejected"] = st.rejected.snapshot()
    stats["profiles"] = fleet.profiles
    stats["ocpp_version"] = ocpp.version
    stats["misfits"] = {"a_only": sorted(st.ids[i] for i in fleet.a_only), "not_following": sorted(
        st.ids[i] for i in fleet.deaf), "not_drawing": sorted(st.ids[i] for i in fleet.not_drawing)}
    stats["profiles_rejected"] = len(fleet.rejected_profiles)
    if fleet.rejected_profiles:
        stats["profiles_rejected_first"] = list(fleet.rejected_profiles[0])
    if latencies:
        ms = np.asarray(latencies) * 1000.0
        stats["ack_ms"] = {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
                           "max": float(ms.max())}
    return stats


async def _await_ack(acks: asyncio.Queue, watch: LivelinessWatch, k: int, timeout_s: float) -> int | None:
    """The gateway's ack of step k (its SetChargingProfiles are answered); None: the step runs on the fail-safe."""
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0 or not (watch.alive("aggregator") and watch.alive("ocpp_gateway")):
            return None
        try:
            msg = await asyncio.wait_for(acks.get(), timeout=min(left, 0.2))
        except TimeoutError:
            continue
        if msg.step == k:
            return msg.commands or 0
