"""OCPP 1.6J charge points on the same `evfleet ocpp-gateway` as 2.0.1 stations, in process against real WebSockets
and a real router, each station OCPP-J frames by hand (plain `websockets` + JSON): the boot's configuration (units read
with GetConfiguration, MeterValueSampleInterval set, the TxDefaultProfile and ChargePointMaxProfile), A-only charge
points never sent W, ClearChargingProfile when a transaction ends, refusals counted per station and reason, malformed
frames answered with 1.6's CALLERRORs on a connection that survives, unknown ids HTTP 404, and basic auth."""

from __future__ import annotations

import asyncio
import base64
import time

import msgpack
import pytest
import websockets

from common.wire.bus import free_port, open_session, router_config
from common.wire.columns import f64_bytes, u8_bytes
from services.ocpp_gateway.config import GatewayConfig, OcppStation, load_credentials
from tests.conftest import plain_session
from tests.ocpp.test_gateway import SITE, Raw, batches, running, wait_row

T0 = "2020-04-01T07:00:00Z"


class ChargePoint16(Raw):
    """A 1.6 charge point in raw OCPP-J: it answers GetConfiguration with `units`, accepts ChangeConfiguration and
    ClearChargingProfile, and accepts every SetChargingProfile unless `refuse` names its purpose (or, not `smart`,
    answers them NotImplemented: no Smart Charging feature profile)."""

    def __init__(self, ws, units: str = "Current,Power", refuse: str = "", smart: bool = True) -> None:
        self.units, self.refuse, self.smart = units, refuse, smart
        super().__init__(ws)

    def answer(self, action: str, payload: dict) -> list:
        if action == "GetConfiguration":
            known = ("ChargingScheduleAllowedChargingRateUnit", "MeterValueSampleInterval")
            return [3, {"configurationKey": [
                {"key": "ChargingScheduleAllowedChargingRateUnit", "readonly": True, "value": self.units},
                {"key": "MeterValueSampleInterval", "readonly": False, "value": "900"}],
                "unknownKey": [k for k in payload.get("key", []) if k not in known]}]
        if action == "SetChargingProfile" and not self.smart:
            return [4, "NotImplemented", "no smart charging", {}]
        if action == "SetChargingProfile":
            purpose = payload["csChargingProfiles"]["chargingProfilePurpose"]
            return [3, {"status": "Rejected" if purpose == self.refuse else "Accepted"}]
        return [3, {"status": "Accepted"}]

    async def boot(self) -> None:
        f = await self.call("BootNotification", {"chargePointVendor": "Acme", "chargePointModel": "AC-22"})
        assert f[0] == 3 and f[2]["status"] == "Accepted", f

    async def settled(self, n: int, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        while len(self.calls) < n:
            assert time.monotonic() < deadline, self.calls
            await asyncio.sleep(0.02)


def command(z, gw_id: str, ev_id: str, kw: float, seq: int = 1) -> None:
    """The aggregator's command for one EV, as it comes on the bus."""
    z.put(f"evfleet/{SITE}/gateway/{gw_id}/cmd", msgpack.packb({
        "v": 1, "seq": seq, "time": time.time(), "gateway_id": gw_id, "ev_id": [ev_id], "power_kw": f64_bytes([kw]),
        "forced": u8_bytes([0]), "valid_until": f64_bytes([time.time() + 600])}))


def connect(port: int, sid: str, **kw):
    return websockets.connect(f"ws://127.0.0.1:{port}/{sid}", subprotocols=["ocpp1.6"], **kw)


def test_boot_units_profiles_transaction_and_bad_input_on_a_gateway_of_both_versions():
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = GatewayConfig(gateway_id="gw16", stations=[OcppStation(id="CP-W", station_limit_kw=22.0),
                                                      OcppStation(id="CP-A", fail_safe_kw=7.0),
                                                      OcppStation(id="CS-2")], batch_s=0.05, meter_interval_s=30)
    with open_session(router_config(ep)), plain_session(ep) as z, running(cfg, ep) as (gw, port):
        out = batches(z, "gw16")

        async def scenario() -> None:
            with pytest.raises(websockets.InvalidStatus) as unknown:
                await connect(port, "CP-9")
            assert unknown.value.response.status_code == 404
            async with connect(port, "CP-W") as w, connect(port, "CP-A") as a, \
                    websockets.connect(f"ws://127.0.0.1:{port}/CS-2", subprotocols=["ocpp1.6", "ocpp2.0.1"]) as v2:
                assert (w.subprotocol, v2.subprotocol) == ("ocpp1.6", "ocpp2.0.1")  # both offered: 2.0.1
                cw, ca = ChargePoint16(w), ChargePoint16(a, units="Current")
                await cw.boot()
                await ca.boot()
                await cw.settled(4)  # GetConfiguration, ChangeConfiguration, TxDefaultProfile, ChargePointMaxProfile
                await ca.settled(3)
                assert [c[0] for c in cw.calls] == ["GetConfiguration", "ChangeConfiguration", "SetChargingProfile",
                                                    "SetChargingProfile"]
                assert cw.calls[1][1] == {"key": "MeterValueSampleInterval", "value": "30"}
                default, cap = (p["csChargingProfiles"] for p in cw.profiles)
                assert (cw.profiles[0]["connectorId"], default["chargingProfilePurpose"],
                        default["chargingSchedule"]["chargingRateUnit"]) == (0, "TxDefaultProfile", "W")
                assert default["chargingSchedule"]["chargingSchedulePeriod"] == [{"startPeriod": 0, "limit": 11000.0}]
                assert (cap["chargingProfilePurpose"], cap["chargingSchedule"]["chargingSchedulePeriod"][0]["limit"]) \
                    == ("ChargePointMaxProfile", 22000.0)
                a_default = ca.profiles[0]["csChargingProfiles"]["chargingSchedule"]
                assert a_default == {"chargingRateUnit": "A", "chargingSchedulePeriod": [
                    {"startPeriod": 0, "limit": 10.1, "numberPhases": 3}]}  # 7 kW fail-safe on 230 V × 3
                # A transaction on the A-only charge point; a command → a TxProfile in A with its transactionId.
                assert (await ca.call("StatusNotification", {"connectorId": 1, "errorCode": "NoError",
                                                             "status": "Preparing"}))[0] == 3
                start = await ca.call("StartTransaction", {"connectorId": 1, "idTag": "CARD-7", "meterStart": 1200,
                                                           "timestamp": T0})
                tx = start[2]["transactionId"]
                assert isinstance(tx, int) and start[2]["idTagInfo"]["status"] == "Accepted"
                meter = {"connectorId": 1, "transactionId": tx, "meterValue": [{"timestamp": T0, "sampledValue": [
                    {"value": "7.2", "measurand": "Current.Import", "phase": p, "unit": "A"} for p in ("L1", "L2",
                                                                                                       "L3")]}]}
                assert (await ca.call("MeterValues", meter))[0] == 3
                # the idTag is the EV id, in lower case (OCPP tokens are case-insensitive)
                await asyncio.to_thread(wait_row, out, "card-7", lambda r: r["plugged"] and
                                        r["power_kw"] == pytest.approx(4.968))
                n = len(ca.profiles)
                command(z, "gw16", "card-7", 5.0)
                await ca.settled(len(ca.calls) + 1)
                assert len(ca.profiles) == n + 1
                tx_profile = ca.profiles[-1]
                prof = tx_profile["csChargingProfiles"]
                assert (tx_profile["connectorId"], prof["chargingProfilePurpose"], prof["transactionId"]) == \
                    (1, "TxProfile", tx)
                assert prof["chargingSchedule"]["chargingRateUnit"] == "A"
                assert all(p["csChargingProfiles"]["chargingSchedule"]["chargingRateUnit"] == "A"
                           for p in ca.profiles)  # an A-only charge point never gets W
                n = len(ca.calls)
                stop = await ca.call("StopTransaction", {"meterStop": 3400, "timestamp": "2020-04-01T07:30:00Z",
                                                         "transactionId": tx, "reason": "EVDisconnected"})
                assert stop[0] == 3
                await ca.settled(n + 1)
                assert ca.calls[n] == ("ClearChargingProfile", {"id": prof["chargingProfileId"]})
                await asyncio.to_thread(wait_row, out, "card-7", lambda r: not r["plugged"])
                # Bad input: 1.6's CALLERROR codes, and the connection goes on.
                assert (await cw.send_raw("hello"))[:3] == [4, "-1", "FormationViolation"]
                assert (await cw.send_raw('[9, "x2", {}]'))[:3] == [4, "x2", "FormationViolation"]
                bad = await cw.call("StartTransaction", {"connectorId": 1, "idTag": "X", "meterStart": 1,
                                                         "timestamp": T0, "colour": "red"})
                assert bad[:3] == [4, bad[1], "FormationViolation"]  # the package's FormatViolation, spelt as 1.6 does
                missing = await cw.call("StartTransaction", {"connectorId": 1})
                assert missing[2] == "ProtocolError"
                wrong = await cw.call("MeterValues", {"connectorId": 1, "meterValue": [{"timestamp": T0,
                                      "sampledValue": [{"value": "50", "measurand": "SoC", "unit": "W"}]}]})
                assert wrong[2] == "PropertyConstraintViolation"
                other = await cw.call("DataTransfer", {"vendorId": "com.acme", "messageId": "x", "data": "y"})
                assert other[2] == {"status": "UnknownVendorId"}
                assert (await cw.call("Heartbeat", {}))[0] == 3  # still served

        asyncio.run(scenario())
        assert gw.counters.station_refusals == {} and gw.counters.profiles_failed == {}
        rejected = gw.rejected.snapshot()
        for reason in ("unknown_station", "not_ocpp_j", "message_type", "bad_unit"):
            assert rejected.get(reason, 0) >= 1, (reason, rejected)


def test_refusals_are_counted_per_station_and_reason():
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = GatewayConfig(gateway_id="gw16r", stations=[OcppStation(id="CP-R")], response_timeout_s=2)
    with open_session(router_config(ep)), running(cfg, ep) as (gw, port):
        async def scenario() -> None:
            async with connect(port, "CP-R") as ws:
                cp = ChargePoint16(ws, units="Current", refuse="TxDefaultProfile")
                await cp.boot()
                await cp.settled(3)
                await asyncio.sleep(0.1)

        asyncio.run(scenario())
        assert gw.counters.station_refusals == {"CP-R": {"default:Rejected": 1}}
        assert gw.counters.profiles_failed == {"default:Rejected": 1}


def test_a_charge_point_without_smart_charging_is_a_fixed_load():
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = GatewayConfig(gateway_id="gw16n", stations=[OcppStation(id="CP-N")], batch_s=0.05)
    with open_session(router_config(ep)), plain_session(ep) as z, running(cfg, ep) as (gw, port):
        seen: list[tuple[bool, float]] = []
        z.declare_subscriber(f"evfleet/{SITE}/gateway/gw16n/status", lambda s: seen.append(_loop_row(s)))

        async def scenario() -> None:
            async with connect(port, "CP-N") as ws:
                cp = ChargePoint16(ws, smart=False)
                await cp.boot()
                start = await cp.call("StartTransaction", {"connectorId": 1, "idTag": "ev-9", "meterStart": 0,
                                                           "timestamp": T0})
                await cp.call("MeterValues", {"connectorId": 1, "transactionId": start[2]["transactionId"],
                                              "meterValue": [{"timestamp": T0, "sampledValue": [
                                                  {"value": "7000", "measurand": "Power.Active.Import"}]}]})
                command(z, "gw16n", "ev-9", 0.0)
                deadline = time.monotonic() + 10
                while not any(nf for nf, _ in seen):
                    assert time.monotonic() < deadline, (seen[-3:], gw.counters.station_refusals)
                    await asyncio.sleep(0.05)

        asyncio.run(scenario())
        assert next(kw for nf, kw in seen if nf) == 7.0  # what it draws is the fixed load
        refusals = gw.counters.station_refusals["CP-N"]
        assert refusals == {"default:callerror:NotImplemented": 1, "tx:callerror:NotImplemented": 3}


def _loop_row(sample) -> tuple[bool, float]:
    from common.wire.columns import EVStatusColumns
    from common.wire.messages import decode

    b = decode(sample.payload.to_bytes(), EVStatusColumns)
    if "ev-9" not in b.ev_id:
        return False, 0.0
    i = b.ev_id.index("ev-9")
    return bool(b.column("not_following")[i]), float(b.column("power_kw")[i])


def test_basic_auth_for_16_charge_points(tmp_path):
    from services.security import ProfileOptions, StationsFile, write_profile

    table = StationsFile.model_validate({"ocpp_gateways": [{"id": "depot", "stations": ["CP-1"]}]})
    write_profile(ProfileOptions(site=SITE, out=tmp_path / "secure", stations=table))
    base = tmp_path / "secure" / "ocpp" / "depot"
    settings = dict(line.split("=", 1) for line in (base / "stations" / "CP-1.txt").read_text().splitlines()
                    if "=" in line and not line.startswith("#"))
    password = settings["AuthorizationKey"]  # the 1.6 security whitepaper's key, beside 2.0.1's
    assert settings["SecurityProfile"] == "1" and password == settings["SecurityCtrlr.BasicAuthPassword"]
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = GatewayConfig(gateway_id="depot", stations=[OcppStation(id="CP-1")], security_profile=1,
                        credentials=base / "credentials.json")
    with open_session(router_config(ep)), running(cfg, ep, creds=load_credentials(base / "credentials.json")) \
            as (gw, port):
        def auth(user: str, pw: str) -> dict:
            return {"Authorization": "Basic " + base64.b64encode(f"{user}:{pw}".encode()).decode()}

        async def scenario() -> None:
            for headers in (None, auth("CP-1", "not-the-password-at-all")):
                with pytest.raises(websockets.InvalidStatus) as refused:
                    await connect(port, "CP-1", additional_headers=headers)
                assert refused.value.response.status_code == 401
            async with connect(port, "CP-1", additional_headers=auth("CP-1", password)) as ws:
                await ChargePoint16(ws).boot()

        asyncio.run(scenario())
        assert gw.counters.refused_connections == {"auth": 2}
