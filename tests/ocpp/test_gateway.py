"""The gateway in process against real WebSockets and a real router: bad input (CALLERROR by the spec, counted,
never on the bus), a flooding station, unknown ids, basic auth from `evfleet secure-profile`, a station that
drops and comes back, and a gateway restart (the station keeps its TxProfile until validTo, then the default)."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import itertools
import json
import queue
import threading
import time

import msgpack
import pytest
import websockets

from common.wire.bus import BusConfig, free_port, open_session, router_config
from common.wire.columns import EVStatusColumns, f64_bytes, u8_bytes
from common.wire.messages import decode
from services.ocpp_gateway.config import GatewayConfig, OcppStation, load_credentials
from services.ocpp_gateway.service import Gateway, GatewayOptions, quiet_ocpp_logging
from tests.conftest import plain_session

SITE = "gwtest"
T0 = "2020-04-01T07:00:00Z"


@contextlib.contextmanager
def running(cfg: GatewayConfig, ep: str, port: int | None = None, creds=None):
    quiet_ocpp_logging()
    port = port or free_port()
    up = threading.Event()
    gw = Gateway(cfg, BusConfig(site=SITE, connect=(ep,)), GatewayOptions(
        listen=f"ws://127.0.0.1:{port}", quiet=True, on_event=lambda what, _: what == "listening" and up.set()),
        creds)
    t = threading.Thread(target=lambda: asyncio.run(gw.run()), daemon=True)
    t.start()
    assert up.wait(20)
    try:
        yield gw, port
    finally:
        gw.stopping = True
        t.join(20)
        assert not t.is_alive()


class Raw:
    """A station speaking OCPP-J frames by hand; answers the gateway's SetChargingProfile with Accepted."""

    def __init__(self, ws) -> None:
        self.ws, self.ids = ws, itertools.count(1)
        self.frames: asyncio.Queue = asyncio.Queue()
        self.profiles: list[dict] = []
        self.calls: list[tuple[str, dict]] = []  # what the gateway asked, in order
        self.task = asyncio.ensure_future(self._read())

    def answer(self, action: str, payload: dict) -> list:
        """The frame that answers the gateway's CALL (after the unique id): CALLRESULT Accepted."""
        return [3, {"status": "Accepted"}]

    async def _read(self) -> None:
        with contextlib.suppress(websockets.ConnectionClosed):
            async for raw in self.ws:
                f = json.loads(raw)
                if f[0] == 2:
                    self.calls.append((f[2], f[3]))
                    if f[2] == "SetChargingProfile":
                        self.profiles.append(f[3])
                    kind, *rest = self.answer(f[2], f[3])
                    await self.ws.send(json.dumps([kind, f[1], *rest]))
                else:
                    await self.frames.put(f)

    async def send_raw(self, text: str) -> list:
        await self.ws.send(text)
        return await asyncio.wait_for(self.frames.get(), 5)

    async def call(self, action: str, payload: dict) -> list:
        return await self.send_raw(json.dumps([2, str(next(self.ids)), action, payload]))

    async def boot(self) -> None:
        f = await self.call("BootNotification", {"chargingStation": {"model": "m", "vendorName": "v"},
                                                 "reason": "PowerUp"})
        assert f[0] == 3 and f[2]["status"] == "Accepted", f


def tx_event(kind: str, seq: int, watts: float, ts: str = T0, tx: str = "t-1") -> dict:
    return {"eventType": kind, "timestamp": ts, "triggerReason": "CablePluggedIn" if kind == "Started" else
            "MeterValuePeriodic", "seqNo": seq, "transactionInfo": {"transactionId": tx, "chargingState": "Charging"},
            "evse": {"id": 1, "connectorId": 1}, "idToken": {"idToken": "ev-7", "type": "Local"},
            "meterValue": [{"timestamp": ts, "sampledValue": [{"value": watts, "measurand": "Power.Active.Import"}]}]}


def batches(z, gw_id: str) -> queue.Queue:
    q: queue.Queue = queue.Queue()
    z.declare_subscriber(f"evfleet/{SITE}/gateway/{gw_id}/status",
                         lambda s: q.put(decode(s.payload.to_bytes(), EVStatusColumns)))
    return q


def wait_row(q: queue.Queue, ev: str, pred, timeout: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        with contextlib.suppress(queue.Empty):
            b = q.get(timeout=left)
            if ev in b.ev_id:
                i = b.ev_id.index(ev)
                row = {"plugged": bool(b.column("plugged")[i]), "power_kw": float(b.column("power_kw")[i])}
                if pred(row):
                    return row
    raise AssertionError(f"no batch with {ev} as wanted")


def tokens(z) -> set[str]:
    return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in z.liveliness().get(f"evfleet/{SITE}/alive/station/*",
                                                                              timeout=2) if r.ok is not None}


def test_bad_input_is_answered_by_the_spec_counted_and_kept_off_the_bus():
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = GatewayConfig(gateway_id="gw1", stations=[OcppStation(id="CS-1")], rate_per_s=5, burst=20, batch_s=0.05)
    with open_session(router_config(ep)), plain_session(ep) as z, running(cfg, ep) as (gw, port):
        out = batches(z, "gw1")

        async def scenario() -> None:
            url = f"ws://127.0.0.1:{port}"
            with pytest.raises(websockets.InvalidStatus) as unknown:
                await websockets.connect(f"{url}/CS-9", subprotocols=["ocpp2.0.1"])
            assert unknown.value.response.status_code == 404
            with pytest.raises(websockets.InvalidStatus) as no_proto:
                await websockets.connect(f"{url}/CS-1")
            assert no_proto.value.response.status_code == 400
            async with websockets.connect(f"{url}/CS-1", subprotocols=["ocpp2.0.1"]) as ws:
                cs = Raw(ws)
                assert (await cs.send_raw("hello"))[:3] == [4, "-1", "RpcFrameworkError"]
                assert (await cs.send_raw('[2, "x1"]'))[:3] == [4, "x1", "RpcFrameworkError"]
                assert (await cs.send_raw('[9, "x2", {}]'))[:3] == [4, "x2", "MessageTypeNotSupported"]
                bad = await cs.call("BootNotification", {"chargingStation": {"model": "m"}})  # no vendor, reason
                assert bad[0] == 4 and bad[2] == "ProtocolError", bad
                await cs.boot()
                assert (await cs.call("TransactionEvent", tx_event("Started", 0, 1000.0)))[0] == 3
                replay = await cs.call("TransactionEvent", tx_event("Started", 0, 9000.0))
                assert replay[:3] == [4, replay[1], "PropertyConstraintViolation"]
                older = await cs.call("TransactionEvent", tx_event("Updated", 1, 9000.0, "2020-04-01T06:00:00Z"))
                assert older[2] == "PropertyConstraintViolation"
                soc_in_watts = [{"value": 50, "measurand": "SoC", "unitOfMeasure": {"unit": "W"}}]
                wrong_unit = await cs.call("MeterValues", {"evseId": 1, "meterValue": [
                    {"timestamp": T0, "sampledValue": soc_in_watts}]})
                assert wrong_unit[2] == "PropertyConstraintViolation"
                # A flood: 60 heartbeats at once against a burst of 20 (the rest of the burst went above).
                for i in range(60):
                    await ws.send(json.dumps([2, f"h{i}", "Heartbeat", {}]))
                answers = [await asyncio.wait_for(cs.frames.get(), 5) for _ in range(60)]
                limited = [a for a in answers if a[0] == 4]
                assert limited and all(a[2] == "GenericError" and "rate" in a[3] for a in limited)
                assert len(limited) < 60
                await asyncio.sleep(1.5)  # the bucket refills: the station is served again
                assert (await cs.call("Heartbeat", {}))[0] == 3

        asyncio.run(scenario())
        # Only the accepted Started reached the bus: 1 kW, not the replay's 9 kW.
        row = wait_row(out, "ev-7", lambda r: r["plugged"])
        assert row["power_kw"] == 1.0
        rejected = gw.rejected.snapshot()
        for reason in ("unknown_station", "not_ocpp_j", "message_type", "out_of_sequence", "out_of_order",
                       "bad_unit", "flood"):
            assert rejected.get(reason, 0) >= 1, (reason, rejected)


def test_a_station_that_drops_is_taken_out_after_the_grace_resumes_and_outlives_a_gateway_restart():
    from ocpp.charge_point import camel_to_snake_case

    from services.charger_sim.ocpp import SimStation

    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = GatewayConfig(gateway_id="gw2", stations=[OcppStation(id="CS-1", fail_safe_kw=7.0)], batch_s=0.05,
                        full_batch_s=0.2, presence_grace_s=0.5)
    port = free_port()
    with open_session(router_config(ep)), plain_session(ep) as z:
        out = batches(z, "gw2")
        url = f"ws://127.0.0.1:{port}/CS-1"

        async def join(seq: int, kind: str) -> Raw:
            ws = await websockets.connect(url, subprotocols=["ocpp2.0.1"])
            cs = Raw(ws)
            await cs.boot()
            assert (await cs.call("TransactionEvent", tx_event(kind, seq, 2000.0)))[0] == 3
            return cs

        with running(cfg, ep, port):
            loop = asyncio.new_event_loop()
            cs = loop.run_until_complete(join(0, "Started"))
            assert wait_row(out, "ev-7", lambda r: r["plugged"])["power_kw"] == 2.0
            assert "CS-1" in tokens(z) and "gw2" in tokens(z)
            loop.run_until_complete(cs.ws.close())
            time.sleep(0.3)
            assert "CS-1" not in tokens(z)  # the socket's token goes with it
            wait_row(out, "ev-7", lambda r: not r["plugged"], timeout=5)  # after the grace: out
            cs = loop.run_until_complete(join(1, "Updated"))  # back within its transaction: it resumes
            wait_row(out, "ev-7", lambda r: r["plugged"])
            default = cs.profiles[0]["chargingProfile"]
            assert default["chargingProfilePurpose"] == "TxDefaultProfile"
            assert default["chargingSchedule"][0]["chargingSchedulePeriod"][0]["limit"] == 7000.0
        # The gateway restarts (the socket dies with it); a new one knows nothing of the transaction.
        loop.run_until_complete(asyncio.sleep(0.2))
        with running(cfg, ep, port):
            cs = loop.run_until_complete(join(2, "Updated"))
            wait_row(out, "ev-7", lambda r: r["plugged"])
            until = time.time() + 600
            z.put(f"evfleet/{SITE}/gateway/gw2/cmd", msgpack.packb({
                "v": 1, "seq": 1, "time": time.time(), "gateway_id": "gw2", "ev_id": ["ev-7"],
                "power_kw": f64_bytes([3.5]), "forced": u8_bytes([0]), "valid_until": f64_bytes([until])}))
            deadline = time.monotonic() + 10
            while not any(p["chargingProfile"]["chargingProfilePurpose"] == "TxProfile" for p in cs.profiles):
                assert time.monotonic() < deadline, cs.profiles
                loop.run_until_complete(asyncio.sleep(0.05))
            tx = next(p for p in cs.profiles if p["chargingProfile"]["chargingProfilePurpose"] == "TxProfile")
            assert tx["chargingProfile"]["transactionId"] == "t-1"
            loop.run_until_complete(cs.ws.close())
            loop.run_until_complete(asyncio.wait_for(cs.task, 5))
        loop.close()
        # What a conformant station then does with the two profiles: the TxProfile until validTo, then the default.
        station = SimStation("CS-1", None, type("Owner", (), {"now": 0.0, "rejected_profiles": [], "profiles": 0})())
        station.tx = "t-1"
        for p in (cs.profiles[0], tx):
            assert station.on_set_profile(**camel_to_snake_case(p)).status == "Accepted"
        assert station.limit(until - 1) == (True, 3.5) and station.limit(until) == (True, 7.0)


def test_security_profile_1_credentials_from_secure_profile(tmp_path):
    from services.security import ProfileOptions, StationsFile, roles, write_profile

    table = StationsFile.model_validate({"ocpp_gateways": [{"id": "depot-ocpp", "stations": ["CS-1", "CS-2"]}]})
    write_profile(ProfileOptions(site=SITE, out=tmp_path / "secure", stations=table))
    base = tmp_path / "secure" / "ocpp" / "depot-ocpp"
    assert (base / "credentials.json").stat().st_mode & 0o777 == 0o600
    password = dict(line.split("=", 1) for line in (base / "stations" / "CS-1.txt").read_text().splitlines()
                    if "=" in line and not line.startswith("#"))["SecurityCtrlr.BasicAuthPassword"]
    assert password not in (base / "credentials.json").read_text()  # the gateway keeps hashes only
    role = next(r for r in roles(SITE, table, simulator=False) if r.user == "depot-ocpp")
    b = f"evfleet/{SITE}"
    assert role.put == (f"{b}/gateway/depot-ocpp/status",) and role.receive == (f"{b}/gateway/depot-ocpp/cmd",)
    assert f"{b}/alive/station/CS-2" in role.tokens and not any("/ev/" in k for k in role.put + role.receive)

    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = GatewayConfig(gateway_id="depot-ocpp", stations=[OcppStation(id="CS-1"), OcppStation(id="CS-2")],
                        security_profile=1, credentials=base / "credentials.json")
    with open_session(router_config(ep)), running(cfg, ep, creds=load_credentials(base / "credentials.json")) \
            as (gw, port):
        def auth(user: str, pw: str) -> dict:
            return {"Authorization": "Basic " + base64.b64encode(f"{user}:{pw}".encode()).decode()}

        async def scenario() -> None:
            url = f"ws://127.0.0.1:{port}"
            for headers in (None, auth("CS-1", "wrong-password-123"), auth("CS-2", password)):
                with pytest.raises(websockets.InvalidStatus) as refused:
                    await websockets.connect(f"{url}/CS-1", subprotocols=["ocpp2.0.1"], additional_headers=headers)
                assert refused.value.response.status_code == 401
            async with websockets.connect(f"{url}/CS-1", subprotocols=["ocpp2.0.1"],
                                          additional_headers=auth("CS-1", password)) as ws:
                await Raw(ws).boot()

        asyncio.run(scenario())
        assert gw.counters.refused_connections == {"auth": 3}
