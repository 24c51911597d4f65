"""1,000 OCPP 2.0.1 (or 1.6J) stations on one `evfleet ocpp-gateway`: how long from a control step's last status to
its last SetChargingProfile, and whether anything is lost (target: ≤ 1 s on 2 cores).

    python benchmarks/bench_ocpp.py [--stations 1000] [--steps 6] [--version 2.0.1|1.6|both]

Real processes for the gateway (`--lockstep`) and the aggregator (greedy on a purchased curve), a router and
the stations in this process: each station is a plain WebSocket speaking OCPP-J frames (light, so that the
stations' own cost stays small beside what is measured), one modulating 11 kW EVSE with an EV plugged in. The
driver plays the simulator's part: per simulation step every station sends a TransactionEvent (Updated, with
its meter values) and waits for the answer; then `Tick(k, statuses=1)`; the aggregator decides (every second
step is a control step: every EV is commanded) and the gateway turns its commands into SetChargingProfiles,
then acks the step. Per control step it prints: statuses (last answer received) → last SetChargingProfile
received at a station, and → the gateway's ack; the profiles received (one per station, or it says what was
lost), and the gateway's counters at the end. Exit 1 if anything was lost or refused.

`--version 1.6`: the same with OCPP 1.6J charge points (subprotocol ocpp1.6): the boot is answered with
GetConfiguration (Current,Power), ChangeConfiguration and the TxDefaultProfile; a plug-in is StatusNotification,
StartTransaction (the gateway numbers it) and StatusNotification Charging; a step's status is MeterValues with the
transactionId. `--version both` runs 2.0.1, then 1.6, in one sitting, and prints the two side by side.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import websockets
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.model.config import Config  # noqa: E402
from common.wire.bus import BusConfig, Keys, free_port, open_session, publisher, router_config  # noqa: E402
from common.wire.columns import EVStatusColumns  # noqa: E402
from common.wire.messages import Tick, decode  # noqa: E402
from services.clock import SimClock  # noqa: E402
from services.ocpp_gateway.site import format_time  # noqa: E402

SITE = "bench"
GW = "bench-gw"


class Station:
    """An OCPP 2.0.1 station in raw OCPP-J frames."""

    subprotocol = "ocpp2.0.1"

    def __init__(self, sid: str, ws) -> None:
        self.sid, self.ws, self.ids = sid, ws, itertools.count(1)
        self.pending: dict[str, asyncio.Future] = {}
        self.profiles: list[tuple[float, dict]] = []  # (arrival, profile)
        self.seq = 0
        self.register_wh = 0.0
        self.reader: asyncio.Task | None = None

    def answer(self, action: str, payload: dict) -> dict:
        return {"status": "Accepted"}

    async def read(self) -> None:
        async for raw in self.ws:
            f = json.loads(raw)
            if f[0] == 2:
                if f[2] == "SetChargingProfile":
                    self.profiles.append((time.perf_counter(), f[3]))
                await self.ws.send(json.dumps([3, f[1], self.answer(f[2], f[3])]))
            else:
                self.pending.pop(f[1]).set_result(f)

    async def boot(self) -> None:
        await self.call("BootNotification", {"chargingStation": {"model": "bench", "vendorName": "evfleet"},
                                             "reason": "PowerUp"})

    async def call(self, action: str, payload: dict) -> list:
        uid = str(next(self.ids))
        fut = self.pending[uid] = asyncio.get_running_loop().create_future()
        await self.ws.send(json.dumps([2, uid, action, payload]))
        f = await asyncio.wait_for(fut, 120)
        if f[0] != 3:
            raise RuntimeError(f"{self.sid}: {f}")
        return f

    def meter(self, ts: str, watts: float) -> list[dict]:
        return [{"timestamp": ts, "sampledValue": [
            {"value": watts, "measurand": "Power.Active.Import", "unitOfMeasure": {"unit": "W"}},
            {"value": self.register_wh, "measurand": "Energy.Active.Import.Register",
             "unitOfMeasure": {"unit": "Wh"}}]}]

    async def plug_in(self, t: float) -> None:
        ts = format_time(t)
        await self.call("StatusNotification", {"timestamp": ts, "connectorStatus": "Occupied", "evseId": 1,
                                               "connectorId": 1})
        await self.call("TransactionEvent", {
            "eventType": "Started", "timestamp": ts, "triggerReason": "CablePluggedIn", "seqNo": 0,
            "transactionInfo": {"transactionId": f"{self.sid}-tx", "chargingState": "EVConnected"},
            "evse": {"id": 1, "connectorId": 1}, "idToken": {"idToken": f"ev-{self.sid}", "type": "Local"},
            "meterValue": self.meter(ts, 0.0)})
        await self.call("NotifyEVChargingNeeds", {"evseId": 1, "chargingNeeds": {
            "requestedEnergyTransfer": "AC_three_phase", "departureTime": format_time(t + 8 * 3600),
            "acChargingParameters": {"energyAmount": 20000, "evMinCurrent": 6, "evMaxCurrent": 16,
                                     "evMaxVoltage": 400}}})

    async def update(self, t: float, watts: float) -> None:
        self.seq += 1
        self.register_wh += watts / 6.0
        ts = format_time(t)
        await self.call("TransactionEvent", {
            "eventType": "Updated", "timestamp": ts, "triggerReason": "MeterValuePeriodic", "seqNo": self.seq,
            "transactionInfo": {"transactionId": f"{self.sid}-tx", "chargingState": "Charging"},
            "meterValue": self.meter(ts, watts)})


class Station16(Station):
    """An OCPP 1.6J charge point in raw OCPP-J frames (values as strings, the unit in each sample)."""

    subprotocol = "ocpp1.6"
    tx: int | None = None

    def answer(self, action: str, payload: dict) -> dict:
        if action == "GetConfiguration":
            return {"configurationKey": [{"key": "ChargingScheduleAllowedChargingRateUnit", "readonly": True,
                                          "value": "Current,Power"}]}
        return {"status": "Accepted"}

    async def boot(self) -> None:
        await self.call("BootNotification", {"chargePointVendor": "evfleet", "chargePointModel": "bench"})

    def meter(self, ts: str, watts: float) -> list[dict]:
        return [{"timestamp": ts, "sampledValue": [
            {"value": f"{watts:.1f}", "measurand": "Power.Active.Import", "unit": "W"},
            {"value": f"{self.register_wh:.1f}", "measurand": "Energy.Active.Import.Register", "unit": "Wh"}]}]

    async def plug_in(self, t: float) -> None:
        ts = format_time(t)
        await self.call("StatusNotification", {"connectorId": 1, "errorCode": "NoError", "status": "Preparing",
                                               "timestamp": ts})
        f = await self.call("StartTransaction", {"connectorId": 1, "idTag": f"ev-{self.sid}", "meterStart": 0,
                                                 "timestamp": ts})
        self.tx = f[2]["transactionId"]
        await self.call("StatusNotification", {"connectorId": 1, "errorCode": "NoError", "status": "Charging",
                                               "timestamp": ts})

    async def update(self, t: float, watts: float) -> None:
        self.register_wh += watts / 6.0
        await self.call("MeterValues", {"connectorId": 1, "transactionId": self.tx,
                                        "meterValue": self.meter(format_time(t), watts)})


async def run(n: int, steps: int, tmp: Path, version: str = "2.0.1") -> tuple[int, dict]:
    ep, ws_port = f"tcp/127.0.0.1:{free_port()}", free_port()
    keys = Keys(SITE)
    (tmp / "gw.json").write_text(json.dumps({"gateway_id": GW, "allow_unknown": True, "burst": 1000,
                                             "station": {"id": "x", "max_power_kw": 11.0, "min_power_kw": 4.1}}))
    (tmp / "curve.csv").write_text("time,kW\n00:00,2000.0\n12:00,2000.0\n")
    config = Config()
    clock = SimClock(config)
    procs = []
    acks: asyncio.Queue = asyncio.Queue()
    batches: list[int] = []
    loop = asyncio.get_running_loop()
    with open_session(router_config(ep)) as _router, open_session(BusConfig(site=SITE, connect=(ep,))) as z:
        def on_ack(s: zenoh.Sample) -> None:
            loop.call_soon_threadsafe(acks.put_nowait, decode(s.payload.to_bytes(), Tick))

        def on_batch(s: zenoh.Sample) -> None:
            b = decode(s.payload.to_bytes(), EVStatusColumns)
            batches.append(int(b.column("plugged").sum()))

        subs = [z.declare_subscriber(f"{keys.ack}/{GW}", on_ack),
                z.declare_subscriber(keys.gateway_status(GW), on_batch)]
        clock_pub = publisher(z, keys.clock)
        logs = {name: (tmp / f"{name}.log").open("w") for name in ("gateway", "aggregator")}
        try:
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "services", "ocpp-gateway", "--listen", f"ws://127.0.0.1:{ws_port}",
                 "--lockstep", "--config", str(tmp / "gw.json"), "--site", SITE, "--connect", ep, "--stats",
                 str(tmp / "gw_stats.json")], stdout=logs["gateway"], stderr=subprocess.STDOUT, cwd=ROOT))
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "services", "aggregator", "--case", "load", "--policy", "greedy",
                 "--reference", str(tmp / "curve.csv"), "--site", SITE, "--connect", ep, "--evs", str(n)],
                stdout=logs["aggregator"], stderr=subprocess.STDOUT, cwd=ROOT))
            stations: list[Station] = []
            t_connect = time.perf_counter()

            async def join(i: int) -> None:
                sid = f"cs{i:04d}"
                kind = Station16 if version == "1.6" else Station
                for _ in range(300):
                    try:
                        ws = await websockets.connect(f"ws://127.0.0.1:{ws_port}/{sid}",
                                                      subprotocols=[kind.subprotocol], max_size=1 << 20,
                                                      ping_interval=None, open_timeout=30)
                        break
                    except OSError:
                        await asyncio.sleep(0.1)
                st = kind(sid, ws)
                st.reader = asyncio.ensure_future(st.read())  # kept: a task nobody holds may be collected
                await st.boot()
                stations.append(st)

            for start in range(0, n, 100):
                await asyncio.gather(*(join(i) for i in range(start, min(n, start + 100))))
            booted_s = time.perf_counter() - t_connect
            print(f"OCPP {version}: {n} stations connected and booted in {booted_s:.1f} s", flush=True)
            await asyncio.sleep(1.0 if version == "1.6" else 0.0)  # the boots' configuration calls answered
            await asyncio.to_thread(_wait_token, z, keys, "aggregator")
            await asyncio.gather(*(s.plug_in(clock.step_epoch(0)) for s in stations))
            lost = 0
            rows = []
            for k in range(steps + 1):
                t = clock.step_epoch(k)
                if k > 0:
                    await asyncio.gather(*(s.update(t, 11000.0) for s in stations))
                t_status = time.perf_counter()  # every station has its status answered
                before = [len(s.profiles) for s in stations]
                clock_pub.put(Tick(seq=k + 1, time=t, step=k, end=k == steps, statuses=1))
                if k == steps:
                    break
                while True:
                    ack = await asyncio.wait_for(acks.get(), 120)
                    if ack.step == k:
                        break
                t_ack = time.perf_counter()
                got = [len(s.profiles) - b for s, b in zip(stations, before, strict=True)]
                if k % 2 == 0:  # a control step: every EV commanded, every station sent its profile
                    last = max(s.profiles[-1][0] for s, g in zip(stations, got, strict=True) if g)
                    missing = sum(1 for g in got if g == 0)
                    lost += missing
                    rows.append((k, sum(got), missing, last - t_status, t_ack - t_status))
                    print(f"control step {k}: {sum(got)} SetChargingProfile(s) at {n} stations ({missing} without); "
                          f"last status → last profile {1000 * (last - t_status):.0f} ms, → gateway ack "
                          f"{1000 * (t_ack - t_status):.0f} ms", flush=True)
            for p in procs:
                p.wait(60)
            stats = json.loads((tmp / "gw_stats.json").read_text())
            shown = ("ocpp_in", "batches", "profiles_sent", "profiles_unchanged", "profiles_failed", "rejected", "evs")
            print(f"gateway: {json.dumps({k: stats[k] for k in shown})}")
            print(f"batches seen on the bus: {len(batches)}, EVs plugged in each: {sorted(set(batches))}")
            worst = max(r[3] for r in rows)
            print(f"worst last status → last SetChargingProfile over {len(rows)} control steps: {1000 * worst:.0f} ms "
                  f"(target 1000 ms); lost: {lost}")
            bad = lost or stats["profiles_failed"] or stats["rejected"] or set(batches) - {n}
            return (1 if bad else 0), {"rows": rows, "booted_s": booted_s, "lost": lost, "stats": stats,
                                       "batches": len(batches)}
        finally:
            for s in subs:
                s.undeclare()
            clock_pub.undeclare()
            for p in procs:
                if p.poll() is None:
                    p.kill()
            for f in logs.values():
                f.close()


def _wait_token(z: zenoh.Session, keys: Keys, service: str) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if [r for r in z.liveliness().get(keys.alive(service), timeout=1) if r.ok is not None]:
            return
        time.sleep(0.1)
    raise SystemExit(f"{service} not up")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stations", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=6, help="simulation steps (every second one a control step)")
    ap.add_argument("--version", choices=("2.0.1", "1.6", "both"), default="2.0.1", help="the stations' OCPP")
    a = ap.parse_args()
    versions = ("2.0.1", "1.6") if a.version == "both" else (a.version,)
    results = {}
    for v in versions:
        with tempfile.TemporaryDirectory() as tmp:
            results[v] = asyncio.run(run(a.stations, a.steps, Path(tmp), v))
    if len(results) > 1:
        print(f"\n{'control step':>12} " + " ".join(f"{'OCPP ' + v + ' profile / ack ms':>26}" for v in versions))
        for i, (k, *_rest) in enumerate(results[versions[0]][1]["rows"]):
            cells = [results[v][1]["rows"][i] for v in versions]
            print(f"{k:>12} " + " ".join(f"{1000 * c[3]:>16.0f} / {1000 * c[4]:>7.0f}" for c in cells))
        for v in versions:
            r = results[v][1]
            print(f"OCPP {v}: booted in {r['booted_s']:.1f} s, lost {r['lost']}, batches {r['batches']}, "
                  f"profiles sent {r['stats']['profiles_sent']}, failed {r['stats']['profiles_failed']}")
    sys.exit(max(code for code, _ in results.values()))


if __name__ == "__main__":
    main()
