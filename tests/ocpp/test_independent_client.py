"""A station written from the OCPP 2.0.1 spec and docs/ocpp.md alone — plain `websockets` and JSON OCPP-J frames,
neither the `ocpp` package nor evfleet code — joins `evfleet ocpp-gateway`, reports an EV and is sent a
SetChargingProfile by `evfleet aggregator --live` (real processes on a loopback router)."""

from __future__ import annotations

import asyncio
import itertools
import json
import subprocess
import time
from datetime import UTC, datetime

import websockets

from tests.conftest import kill_all, plain_session, start_service

SITE = "indep"


def stamp(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


class Station:
    """OCPP-J by hand: CALL [2, id, action, payload] → CALLRESULT [3, id, payload] or CALLERROR [4, …]."""

    def __init__(self, ws) -> None:
        self.ws, self.ids = ws, itertools.count(1)
        self.profiles: asyncio.Queue = asyncio.Queue()
        self.results: dict[str, asyncio.Future] = {}

    async def reader(self) -> None:
        async for raw in self.ws:
            frame = json.loads(raw)
            if frame[0] == 2:  # the CSMS calls us: accept every charging profile (what a station does)
                assert frame[2] == "SetChargingProfile", frame
                await self.ws.send(json.dumps([3, frame[1], {"status": "Accepted"}]))
                await self.profiles.put(frame[3])
            else:
                self.results.pop(frame[1]).set_result(frame)

    async def call(self, action: str, payload: dict) -> dict:
        uid = str(next(self.ids))
        self.results[uid] = asyncio.get_running_loop().create_future()
        await self.ws.send(json.dumps([2, uid, action, payload]))
        frame = await asyncio.wait_for(self.results[uid], 10)
        assert frame[0] == 3, frame  # a CALLRESULT, not a CALLERROR
        return frame[2]


async def station_session(url: str) -> tuple[dict, list[dict]]:
    async with websockets.connect(url, subprotocols=["ocpp2.0.1"]) as ws:
        assert ws.subprotocol == "ocpp2.0.1"
        cs = Station(ws)
        reader = asyncio.ensure_future(cs.reader())
        boot = await cs.call("BootNotification", {"chargingStation": {"model": "Wallbox-X", "vendorName": "Acme"},
                                                  "reason": "PowerUp"})
        assert boot["status"] == "Accepted"
        now = time.time()
        await cs.call("StatusNotification", {"timestamp": stamp(now), "connectorStatus": "Occupied", "evseId": 1,
                                             "connectorId": 1})
        meter = [{"timestamp": stamp(now), "sampledValue": [
            {"value": 0, "measurand": "Power.Active.Import", "unitOfMeasure": {"unit": "W"}},
            {"value": 1000, "measurand": "Energy.Active.Import.Register", "unitOfMeasure": {"unit": "Wh"}}]}]
        await cs.call("TransactionEvent", {
            "eventType": "Started", "timestamp": stamp(now), "triggerReason": "CablePluggedIn", "seqNo": 0,
            "transactionInfo": {"transactionId": "tx-1", "chargingState": "EVConnected"},
            "evse": {"id": 1, "connectorId": 1}, "idToken": {"idToken": "CARD0042", "type": "ISO14443"},
            "meterValue": meter})
        needs = await cs.call("NotifyEVChargingNeeds", {"evseId": 1, "chargingNeeds": {
            "requestedEnergyTransfer": "AC_three_phase", "departureTime": stamp(now + 8 * 3600),
            "acChargingParameters": {"energyAmount": 12000, "evMinCurrent": 6, "evMaxCurrent": 16,
                                     "evMaxVoltage": 400}}})
        assert needs["status"] == "Accepted"
        await cs.call("MeterValues", {"evseId": 1, "meterValue": meter})
        got = []
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            p = await asyncio.wait_for(cs.profiles.get(), deadline - time.monotonic())
            got.append(p)
            prof = p["chargingProfile"]
            if prof["chargingProfilePurpose"] == "TxProfile" and \
                    prof["chargingSchedule"][0]["chargingSchedulePeriod"][0]["limit"] > 0:
                reader.cancel()
                return boot, got
        raise AssertionError(f"no TxProfile; got {got}")


def test_a_station_from_the_spec_joins_reports_an_ev_and_is_sent_a_profile(tmp_path):
    from common.wire.bus import free_port, open_session, router_config

    ep, ws_port = f"tcp/127.0.0.1:{free_port()}", free_port()
    (tmp_path / "gw.toml").write_text(
        'gateway_id = "depot"\nbatch_s = 0.2\n[[stations]]\nid = "CS-1"\nmax_power_kw = 11.0\nmin_power_kw = 4.1\n')
    (tmp_path / "curve.csv").write_text("time,kW\n00:00,6.0\n12:00,6.0\n")  # 6 kW bought all day
    procs: list[subprocess.Popen] = []
    with open_session(router_config(ep)), plain_session(ep) as z:
        try:
            procs.append(start_service("ocpp-gateway", "--listen", f"ws://127.0.0.1:{ws_port}", "--config",
                                       str(tmp_path / "gw.toml"), "--site", SITE, "--connect", ep,
                                       log=tmp_path / "gateway.log"))
            procs.append(start_service("aggregator", "--live", "--case", "load", "--policy", "greedy", "--period",
                                       "0.5", "--reference", str(tmp_path / "curve.csv"), "--site", SITE,
                                       "--connect", ep, log=tmp_path / "aggregator.log"))
            url = f"ws://127.0.0.1:{ws_port}/CS-1"
            for _ in range(100):  # the gateway's process starting
                try:
                    boot, profiles = asyncio.run(station_session(url))
                    break
                except OSError:
                    time.sleep(0.2)
            else:
                raise AssertionError((tmp_path / "gateway.log").read_text())
            assert boot["interval"] > 0 and "currentTime" in boot
            default, tx = profiles[0], profiles[-1]
            assert (default["evseId"], default["chargingProfile"]["chargingProfilePurpose"]) == (0, "TxDefaultProfile")
            # Plugged in between two decisions it is idle (0 W) until the next one, never left on the fail-safe;
            # every TxProfile of the transaction has one id (a new id would be refused, K01.FR.06).
            for idle in profiles[1:-1]:
                assert idle["chargingProfile"]["chargingSchedule"][0]["chargingSchedulePeriod"][0]["limit"] == 0
                assert idle["chargingProfile"]["id"] == tx["chargingProfile"]["id"]
            p = tx["chargingProfile"]
            assert tx["evseId"] == 1 and p["transactionId"] == "tx-1" and p["stackLevel"] == 0
            period = p["chargingSchedule"][0]
            assert period["chargingRateUnit"] == "W" and period["chargingSchedulePeriod"][0]["startPeriod"] == 0
            # 6 kW bought, one modulating EV between 6 A (4.1 kW) and 11 kW: it is told the 6 kW.
            assert period["chargingSchedulePeriod"][0]["limit"] == 6000.0
            valid_to = datetime.fromisoformat(p["validTo"]).timestamp()
            assert time.time() - 5 < valid_to < time.time() + 60  # the command's expiry (1.25 control periods)
            # Its presence on the bus while it was connected: zenoh drops the token with the socket.
            tokens = [str(r.ok.key_expr) for r in z.liveliness().get(f"evfleet/{SITE}/alive/station/*", timeout=2)
                      if r.ok is not None]
            assert f"evfleet/{SITE}/alive/station/depot" in tokens
        finally:
            kill_all(procs)
