"""The closed loop end to end: three OCPP 1.6J charge points written from the spec (plain `websockets` + JSON
frames, neither the `ocpp` package nor evfleet code on their side) on `evfleet ocpp-gateway`, and `evfleet aggregator
--live` (a process) buying 16 kW. They charge under evfleet's profiles (the A-only one only ever in A); the one whose
firmware ignores its 0 kW limit is flagged within 3 metering intervals and becomes a fixed load the others make up
for; a connector in SuspendedEV leaves the count; a station that follows again is counted on again."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import queue
import time
from datetime import UTC, datetime

import pytest
import websockets

from common.wire.bus import free_port, open_session, router_config
from common.wire.messages import Telemetry, decode
from services.ocpp_gateway.config import GatewayConfig, IdTokenEntry, OcppStation
from tests.conftest import kill_all, plain_session, start_service
from tests.ocpp.test_gateway import SITE, running

INTERVAL_S = 0.4  # the charge points' metering interval (MeterValueSampleInterval, scaled down)
MAX_W = 11000.0


def stamp(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


class ChargePoint:
    """OCPP-J 1.6 by hand. It draws what its profiles allow (TxProfile until validTo, else the TxDefaultProfile;
    A per phase at 230 V), or 11 kW whatever they say when `deaf`, or nothing when `suspended` (SuspendedEV)."""

    def __init__(self, ws, idtag: str, units: str) -> None:
        self.ws, self.idtag, self.units = ws, idtag, units
        self.ids = itertools.count(1)
        self.results: dict[str, asyncio.Future] = {}
        self.default_w: float | None = None
        self.tx_profile: tuple[float, float] | None = None  # (W, validTo)
        self.profiles: list[dict] = []
        self.accepted: list[tuple[float, float]] = []  # (when, TxProfile W)
        self.meters: list[float] = []  # when each MeterValues was answered
        self.deaf = self.suspended = False
        self.tx: int | None = None

    async def reader(self) -> None:
        async for raw in self.ws:
            f = json.loads(raw)
            if f[0] != 2:
                self.results.pop(f[1]).set_result(f)
                continue
            action, p = f[2], f[3]
            answer: dict = {"status": "Accepted"}
            if action == "GetConfiguration":
                answer = {"configurationKey": [{"key": "ChargingScheduleAllowedChargingRateUnit", "readonly": True,
                                                "value": self.units}]}
            elif action == "SetChargingProfile":
                prof = p["csChargingProfiles"]
                self.profiles.append(prof)
                sched = prof["chargingSchedule"]
                limit = sched["chargingSchedulePeriod"][0]["limit"]
                w = limit if sched["chargingRateUnit"] == "W" else limit * 230.0 * \
                    sched["chargingSchedulePeriod"][0].get("numberPhases", 3)
                if sched["chargingRateUnit"] == "W" and self.units == "Current":
                    answer = {"status": "Rejected"}  # what an A-only charge point does with W
                elif prof["chargingProfilePurpose"] == "TxDefaultProfile":
                    self.default_w = w
                elif prof["chargingProfilePurpose"] == "TxProfile":
                    if prof.get("transactionId") != self.tx:
                        answer = {"status": "Rejected"}
                    else:
                        until = datetime.fromisoformat(prof["validTo"].replace("Z", "+00:00")).timestamp()
                        self.tx_profile = (w, until)
                        self.accepted.append((time.time(), w))
            await self.ws.send(json.dumps([3, f[1], answer]))

    async def call(self, action: str, payload: dict) -> dict:
        uid = str(next(self.ids))
        self.results[uid] = asyncio.get_running_loop().create_future()
        await self.ws.send(json.dumps([2, uid, action, payload]))
        frame = await asyncio.wait_for(self.results[uid], 10)
        assert frame[0] == 3, frame
        return frame[2]

    def draw_w(self) -> float:
        if self.deaf:
            return MAX_W
        if self.suspended:
            return 0.0
        held = self.tx_profile[0] if self.tx_profile and self.tx_profile[1] > time.time() else self.default_w
        return min(MAX_W, held if held is not None else MAX_W)

    async def status(self, status: str) -> None:
        await self.call("StatusNotification", {"connectorId": 1, "errorCode": "NoError", "status": status,
                                               "timestamp": stamp(time.time())})

    async def run(self, stop: asyncio.Event) -> None:
        reader = asyncio.ensure_future(self.reader())
        boot = await self.call("BootNotification", {"chargePointVendor": "Acme", "chargePointModel": "AC-11"})
        assert boot["status"] == "Accepted"
        await self.status("Preparing")
        start = await self.call("StartTransaction", {"connectorId": 1, "idTag": self.idtag, "meterStart": 0,
                                                     "timestamp": stamp(time.time())})
        self.tx = start["transactionId"]
        await self.status("Charging")
        wh = 0.0
        while not stop.is_set():
            w = self.draw_w()
            wh += w * INTERVAL_S / 3600.0
            await self.call("MeterValues", {"connectorId": 1, "transactionId": self.tx, "meterValue": [
                {"timestamp": stamp(time.time()), "sampledValue": [
                    {"value": f"{w:.1f}", "measurand": "Power.Active.Import", "unit": "W"},
                    {"value": f"{wh:.1f}", "measurand": "Energy.Active.Import.Register", "unit": "Wh"}]}]})
            self.meters.append(time.time())
            await asyncio.sleep(INTERVAL_S)
        reader.cancel()


@pytest.mark.slow
def test_non_followers_and_suspended_evs_are_not_counted_on_and_the_others_make_up(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    stations = [OcppStation(id=f"CP-{i}", max_power_kw=11.0, min_power_kw=4.1) for i in (1, 2, 3)]
    # No ISO 15118 in 1.6: each driver's card says how long it stays and what it needs (the laxity order 1, 2, 3).
    tokens = {f"CARD-{i}": IdTokenEntry(ev_id=f"ev-{i}", stay_h=1.0 + 2 * i, energy_kwh=20.0) for i in (1, 2, 3)}
    cfg = GatewayConfig(gateway_id="loop", stations=stations, id_tokens=tokens, batch_s=0.05, full_batch_s=1.0)
    (tmp_path / "curve.csv").write_text("time,kW\n00:00,16.0\n12:00,16.0\n")  # 16 kW bought all day
    tel: queue.Queue = queue.Queue()
    with open_session(router_config(ep)), plain_session(ep) as z, running(cfg, ep) as (gw, port):
        z.declare_subscriber(f"evfleet/{SITE}/telemetry", lambda s: tel.put(decode(s.payload.to_bytes(), Telemetry)))
        flags: list[tuple[float, str, bool]] = []
        gw.opts.on_event = lambda what, d: what == "flag" and flags.append((time.time(), d[1], d[2]))
        procs = [start_service("aggregator", "--live", "--case", "load", "--policy", "greedy", "--period", "0.5",
                               "--reference", str(tmp_path / "curve.csv"), "--site", SITE, "--connect", ep,
                               log=tmp_path / "aggregator.log")]
        try:
            async def scenario() -> dict:
                socks = [await websockets.connect(f"ws://127.0.0.1:{port}/CP-{i}", subprotocols=["ocpp1.6"])
                         for i in (1, 2, 3)]
                cp1, cp2, cp3 = (ChargePoint(ws, f"CARD-{i}", "Current" if i == 2 else "Current,Power")
                                 for i, ws in zip((1, 2, 3), socks, strict=True))
                cp3.deaf = True  # its firmware charges at 11 kW whatever it holds
                stop = asyncio.Event()
                runs = [asyncio.ensure_future(cp.run(stop)) for cp in (cp1, cp2, cp3)]
                seen: dict = {}

                async def until(what: str, pred, timeout: float = 30.0) -> Telemetry:
                    deadline = time.monotonic() + timeout
                    while time.monotonic() < deadline:
                        for r in runs:
                            if r.done():
                                r.result()  # a charge point failed: say why
                        with contextlib.suppress(queue.Empty):
                            t = await asyncio.to_thread(tel.get, True, 0.5)
                            if pred(t):
                                seen[what] = t
                                return t
                    raise AssertionError(f"{what}: not seen; {(tmp_path / 'aggregator.log').read_text()[-2000:]}")

                await until("flagged", lambda t: t.not_following == ["CP-3"])
                seen["flag_at"] = next(at for at, kind, on in flags if kind == "not_following" and on)
                # The others make up: CP-1 takes what the 11 kW fixed load leaves of the 16 kW, CP-2 nothing.
                await until("made_up", lambda t: t.fixed_kw == 11.0 and cp1.accepted and cp1.accepted[-1][1] == 5000.0
                            and cp2.accepted and cp2.accepted[-1][1] == 0.0)
                await asyncio.sleep(2 * INTERVAL_S)  # the draws of the new limits metered
                seen["made_up_fleet"] = await until("fleet", lambda t: t.not_following == ["CP-3"] and
                                                    abs(t.fleet_kw - 16.0) < 0.2)
                # CP-1's EV stops taking power: SuspendedEV. It leaves H_t; CP-2 takes its place.
                cp1.suspended = True
                await cp1.status("SuspendedEV")
                await until("suspended", lambda t: t.not_drawing == ["CP-1"] and t.n_max == 1 and
                            cp2.accepted[-1][1] > 0 and cp1.accepted[-1][1] == 0.0)
                # CP-3's firmware is fixed: it follows its 0 kW, and is counted on again.
                cp3.deaf = False
                await until("follows", lambda t: t.not_following == [] and t.fixed_kw == 0.0)
                stop.set()
                await asyncio.gather(*runs)
                seen["cps"] = (cp1, cp2, cp3)
                for ws in socks:
                    await ws.close()
                return seen

            seen = asyncio.run(scenario())
        finally:
            kill_all(procs)
    cp1, cp2, cp3 = seen["cps"]
    # Charged under evfleet's profiles: the TxDefaultProfile at boot, then TxProfiles with the transaction's id.
    for cp in (cp1, cp2, cp3):
        assert cp.profiles[0]["chargingProfilePurpose"] == "TxDefaultProfile"
        assert all(p["transactionId"] == cp.tx for p in cp.profiles[1:])
        assert {p["chargingProfileId"] for p in cp.profiles[1:]} == {101}  # one id per connector, reused
    assert any(w > 0 for _, w in cp1.accepted)
    assert all(p["chargingSchedule"]["chargingRateUnit"] == "A" for p in cp2.profiles)  # A-only: never W
    assert all(p["chargingSchedule"]["chargingRateUnit"] == "W" for p in cp1.profiles)
    # Flagged within 3 metering intervals of the 0 kW TxProfile it ignores.
    told_zero = next(at for at, w in cp3.accepted if w == 0.0)
    readings = [m for m in cp3.meters if told_zero < m <= seen["flag_at"]]
    assert 1 <= len(readings) <= 3, (len(readings), told_zero, seen["flag_at"])
    assert seen["flagged"].fixed_kw == 11.0
