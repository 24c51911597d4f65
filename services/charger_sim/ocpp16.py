"""The simulated stations as OCPP 1.6J charge points (`charger-sim --protocol ocpp16`).

The fleet, the steps and the physics are `ocpp.OcppFleet`'s; this is what a 1.6 charge point says and keeps
(over `ocpp_station`'s state, shared with 2.0.1's).
Per step, for an EV that plugs in: StatusNotification Preparing, StartTransaction (idTag
`ocpp_station.id_token`: the EV id, or a replay's driver; the gateway answers the transactionId), the evfleet
extension over DataTransfer, StatusNotification (Charging, SuspendedEV or SuspendedEVSE), MeterValues; for a
plugged EV: MeterValues (Power.Active.Import, Energy.Active.Import.Register, Current.Import per phase, SoC), the
extension, and a StatusNotification when its state changed; for one that leaves: the extension (what the stay
lacked), StopTransaction (EVDisconnected, with the last interval's meter values) and StatusNotification Available.

Each charge point checks a SetChargingProfile as a conformant 1.6 one does (§3.13, §5.16) and refuses one that
breaks a rule (`profiles_rejected`): purposes per connector, a TxProfile only in a transaction and with its
id, the units ChargingScheduleAllowedChargingRateUnit allows (an A-only one: Current), stack levels up to
ChargeProfileMaxStackLevel, periods from 0 and increasing, one decimal. It answers GetConfiguration,
ChangeConfiguration and ClearChargingProfile.
"""

from __future__ import annotations

import json
import math

import websockets
from ocpp.routing import on
from ocpp.v16 import ChargePoint, call, call_result
from ocpp.v16.enums import Action

from services.charger_sim.ocpp_station import (
    SIM_VOLTAGE_V,
    Messages,
    Msg,
    Owner,
    SimHolds,
    id_token,
    schedule_kw,
    soc_of,
)
from services.ocpp_gateway.site import VENDOR, parse_time

MAX_STACK_LEVEL = 3
METER_INTERVAL_S = 600  # what the simulated charge point starts with (the gateway sets its own)


class SimStation16(SimHolds, ChargePoint):
    """One simulated 1.6 charge point with one connector: it keeps the profiles a conformant one keeps."""

    def __init__(self, station_id: str, ws: websockets.ClientConnection | None, owner: Owner) -> None:
        ChargePoint.__init__(self, station_id, ws, response_timeout=60)
        self._hold_init(owner)
        self.config = {"MeterValueSampleInterval": str(METER_INTERVAL_S), "ChargeProfileMaxStackLevel":
                       str(MAX_STACK_LEVEL), "NumberOfConnectors": "1", "ChargingScheduleMaxPeriods": "24",
                       "MaxChargingProfilesInstalled": "10"}
        self.profiles: dict[int, tuple[int, str, int]] = {}  # chargingProfileId → (connector, purpose, stack level)

    def units(self) -> str:
        return "Current" if self.a_only else "Current,Power"

    @on(Action.get_configuration)
    def on_get_configuration(self, key: list | None = None, **_: object) -> call_result.GetConfiguration:
        known = self.config | {"ChargingScheduleAllowedChargingRateUnit": self.units()}
        asked = key if key else list(known)
        return call_result.GetConfiguration(
            configuration_key=[{"key": k, "readonly": k != "MeterValueSampleInterval", "value": known[k]}
                               for k in asked if k in known],
            unknown_key=[k for k in asked if k not in known] or None)

    @on(Action.change_configuration)
    def on_change_configuration(self, key: str, value: str, **_: object) -> call_result.ChangeConfiguration:
        if key != "MeterValueSampleInterval":
            return call_result.ChangeConfiguration(status="NotSupported" if key not in self.config else "Rejected")
        if not value.isdigit():
            return call_result.ChangeConfiguration(status="Rejected")
        self.config[key] = value
        return call_result.ChangeConfiguration(status="Accepted")

    @on(Action.clear_charging_profile)
    def on_clear(self, id: int | None = None, connector_id: int | None = None,
                 charging_profile_purpose: str | None = None, **_: object) -> call_result.ClearChargingProfile:
        gone = [pid for pid, (conn, purpose, _lvl) in self.profiles.items()
                if (id is None or pid == id) and (connector_id is None or conn == connector_id)
                and (charging_profile_purpose is None or purpose == charging_profile_purpose)]
        for pid in gone:
            _conn, purpose, _lvl = self.profiles.pop(pid)
            if purpose == "TxProfile":
                self.tx_profile = None
            elif purpose == "TxDefaultProfile":
                self.default_kw = None
            else:
                self.max_kw = math.inf
        return call_result.ClearChargingProfile(status="Accepted" if gone else "Unknown")

    @on(Action.set_charging_profile)
    def on_set_profile(self, connector_id: int, cs_charging_profiles: dict,
                       **_: object) -> call_result.SetChargingProfile:
        p = cs_charging_profiles
        reason = self._check(connector_id, p)
        if reason is not None:
            self.owner.rejected_profiles.append((self.id, reason))
            return call_result.SetChargingProfile(status="Rejected")
        kw = schedule_kw(p["charging_schedule"])
        purpose, pid = p["charging_profile_purpose"], int(p["charging_profile_id"])
        # The same id, or the same stack level and purpose on the connector, replaces the old one.
        for old, (conn, pur, lvl) in list(self.profiles.items()):
            if old == pid or (conn == connector_id and pur == purpose and lvl == p["stack_level"]):
                del self.profiles[old]
        self.profiles[pid] = (connector_id, purpose, int(p["stack_level"]))
        if purpose == "TxDefaultProfile":
            self.default_kw = kw
        elif purpose == "ChargePointMaxProfile":
            self.max_kw = kw
        else:
            until = parse_time(p["valid_to"]) if "valid_to" in p else math.inf
            self.tx_profile = (pid, kw, until)
        self.owner.profiles += 1
        return call_result.SetChargingProfile(status="Accepted")

    def _check(self, connector_id: int, p: dict) -> str | None:
        """The 1.6 rules a real charge point enforces (shared/notes/ocpp.md); the reason it refuses, or None."""
        purpose = p.get("charging_profile_purpose")
        if not 0 <= connector_id <= 1:
            return "connectorId"
        if purpose == "ChargePointMaxProfile" and connector_id != 0:
            return "ChargePointMaxProfile on a connector"
        if purpose == "TxProfile":
            if connector_id == 0:
                return "TxProfile on connector 0"
            if self.tx is None:
                return "TxProfile without a transaction"
            if p.get("transaction_id") != self.tx:  # evfleet always names it (the note's rule)
                return "transactionId"
        elif purpose not in ("TxDefaultProfile", "ChargePointMaxProfile"):
            return "purpose"
        if not 0 <= int(p.get("stack_level", -1)) <= MAX_STACK_LEVEL:
            return "stackLevel"
        kind = p.get("charging_profile_kind")
        sched = p.get("charging_schedule") or {}
        if kind == "Recurring" and "recurrency_kind" not in p:
            return "recurrencyKind"
        if kind not in ("Absolute", "Recurring", "Relative"):
            return "kind"
        unit = sched.get("charging_rate_unit")
        if unit not in ("A", "W") or (unit == "W" and self.a_only):
            return "chargingRateUnit"
        periods = sched.get("charging_schedule_period", [])
        if not periods or periods[0].get("start_period") != 0:
            return "startPeriod"
        starts = [q.get("start_period") for q in periods]
        if starts != sorted(set(starts)):
            return "startPeriod order"
        for q in periods:
            if round(float(q["limit"]), 1) != float(q["limit"]) or not 1 <= q.get("number_phases", 3) <= 3:
                return "limit"
        return None


class Messages16(Messages):
    """OCPP 1.6: StatusNotification, Start/StopTransaction, MeterValues, the extension over DataTransfer."""

    def boot(self) -> object:
        return call.BootNotification(charge_point_model="evfleet-sim", charge_point_vendor="evfleet")

    def _status(self, cp: SimHolds, state: str, ts: str) -> list[Msg]:
        if cp.state == state:
            return []
        cp.state = state
        return [Msg(cp, call.StatusNotification(connector_id=1, error_code="NoError", status=state, timestamp=ts))]

    def _extension(self, cp: SimHolds, rep, i: int, full: bool = False, departure: bool = False) -> list[Msg]:
        """The evfleet extension over DataTransfer (the simulator's numbers to the bit), unless not `exact`."""
        fl = self.fleet
        ext = fl.ext(rep, i, full)
        if ext is None:
            return []
        ext.pop("vendor_id")
        data = {"connectorId": 1} | {_camel(k): v for k, v in ext.items()}
        if departure:
            data["departure"] = fl.departure_s(rep, i)
        return [Msg(cp, call.DataTransfer(vendor_id=VENDOR, message_id="EVStatus", data=json.dumps(data)))]

    def _meter(self, cp: SimHolds, ts: str, power_kw: float, soc: float | None, phases: int = 3) -> list[dict]:
        amps = power_kw * 1000.0 / (SIM_VOLTAGE_V * phases)
        samples = [{"value": repr(power_kw), "measurand": "Power.Active.Import", "unit": "kW"},
                   {"value": repr(cp.register_kwh), "measurand": "Energy.Active.Import.Register", "unit": "kWh"}]
        samples += [{"value": f"{amps:.3f}", "measurand": "Current.Import", "phase": f"L{k}", "unit": "A"}
                    for k in range(1, phases + 1)]
        if soc is not None:
            samples.append({"value": repr(soc * 100.0), "measurand": "SoC", "unit": "Percent", "location": "EV"})
        return [{"timestamp": ts, "sampled_value": samples}]

    def _meter_call(self, cp: SimHolds, ts: str, power_kw: float, soc: float | None) -> Msg:
        meter = self._meter(cp, ts, power_kw, soc)
        return Msg(cp, lambda: call.MeterValues(connector_id=1, transaction_id=cp.tx, meter_value=meter))

    def update(self, cp: SimHolds, i: int, rep, ts: str, now: float) -> list[Msg]:
        fl = self.fleet
        f = fl.st.fleet
        state = cp.offer_state(now, fl.takes(i))
        return [self._meter_call(cp, ts, float(f.power_kw[i]), soc_of(rep, i)), *self._extension(cp, rep, i),
                *self._status(cp, state, ts)]

    def arrival(self, cp: SimHolds, i: int, rep, ts: str, now: float) -> list[Msg]:
        fl = self.fleet
        cp.tx_count += 1
        cp.ev, cp.tx, cp.tx_profile, cp.state = i, None, None, None

        def started(res: object) -> None:
            cp.tx = getattr(res, "transaction_id", None)

        # idTag is required in 1.6: a replay's session without a driver sends an empty one (no driver).
        start = Msg(cp, call.StartTransaction(connector_id=1, id_tag=id_token(fl.st, rep, i, "1.6") or "",
                                              meter_start=round(cp.register_kwh * 1000.0), timestamp=ts), started)
        return [*self._status(cp, "Preparing", ts), start, *self._extension(cp, rep, i, full=True, departure=True),
                *self._status(cp, cp.offer_state(now, fl.takes(i)), ts),
                self._meter_call(cp, ts, float(fl.st.fleet.power_kw[i]), soc_of(rep, i))]

    def departure(self, cp: SimHolds, i: int, rep, ts: str) -> list[Msg]:
        fl = self.fleet
        tx = cp.tx
        meter = self._meter(cp, ts, float(fl.st.fleet.power_kw[i]), None)
        stop = Msg(cp, call.StopTransaction(meter_stop=round(cp.register_kwh * 1000.0), timestamp=ts,
                                            transaction_id=tx, reason="EVDisconnected", transaction_data=meter))
        out = [*self._extension(cp, rep, i), stop]
        cp.ev, cp.tx, cp.tx_profile = None, None, None  # a TxProfile ends with its transaction
        cp.profiles = {k: v for k, v in cp.profiles.items() if v[1] != "TxProfile"}  # type: ignore[attr-defined]
        return out + self._status(cp, "Available", ts)


def _camel(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(w.capitalize() for w in rest)
