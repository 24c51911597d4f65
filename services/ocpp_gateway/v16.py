"""OCPP 1.6J on the gateway's one state machine (`site.Site`): what a charge point tells, what it is sent.

In (the payloads as the `ocpp` package hands them to handlers: snake_case keys): StatusNotification,
StartTransaction (the gateway numbers the transaction), MeterValues, StopTransaction, DataTransfer (the
evfleet extension; any other vendor is answered UnknownVendorId). Out: SetChargingProfile payloads
(TxDefaultProfile and ChargePointMaxProfile on connector 0, TxProfile with the transaction's id),
ClearChargingProfile of what evfleet set, the GetConfiguration keys read at boot and the units they allow.
docs/ocpp.md has the mapping beside 2.0.1's; what is refused raises `RefusedError` (2.0.1's codes, which
the link spells the 1.6 way: `CALLERROR_CODES`).

A 1.6 connector is an `Evse` of the site (connectorId = its id); 1.6 carries no departure and no energy
need, so the configured defaults apply (id tag, then station, then `[defaults]`), as for a 2.0.1 station
without ISO 15118. The evfleet extension over DataTransfer (vendorId `org.evfleet`, messageId `EVStatus`,
`data` a JSON object with `connectorId` and any of `energyNeededKwh`, `energyToFullKwh`, `maxPowerKw`,
`minPowerKw`, `modulating`, `departure` (epoch s)) carries the simulator's numbers exactly.
"""

from __future__ import annotations

import json

from ocpp.charge_point import camel_to_snake_case

from common.wire.messages import MAX_TIME_S
from services.ocpp_gateway.config import OcppStation
from services.ocpp_gateway.site import (
    OUT_OF_SERVICE,
    TX_DEFAULT_ID,
    TX_PROFILE_BASE,
    VENDOR,
    Evse,
    RefusedError,
    Site,
    Station,
    extension_fields,
    format_time,
    parse_time,
    period,
    read_samples,
)

MAX_PROFILE_ID = 2  # the ChargePointMaxProfile, on connector 0
RATE_UNIT_KEY = "ChargingScheduleAllowedChargingRateUnit"
INTERVAL_KEY = "MeterValueSampleInterval"
CONFIG_KEYS = [RATE_UNIT_KEY, "ChargeProfileMaxStackLevel", "NumberOfConnectors", INTERVAL_KEY]
EXTENSION_MESSAGE = "EVStatus"
PLUGGED = {"Preparing", "Charging", "SuspendedEV", "SuspendedEVSE"}  # an EV is connected (Finishing: its stay is over)
# 2.0.1's CALLERROR codes (the `ocpp` package's and ours) as OCPP-J 1.6 spells them (its errata keep the typos).
CALLERROR_CODES = {"FormatViolation": "FormationViolation", "OccurrenceConstraintViolation":
                   "OccurenceConstraintViolation", "RpcFrameworkError": "FormationViolation",
                   "MessageTypeNotSupported": "FormationViolation"}
SINCE_EVER = "1970-01-01T00:00:00Z"  # an Absolute schedule that has always been in force


def _times(meter_value: object) -> list[float]:
    return [parse_time(mv.get("timestamp")) for mv in meter_value if isinstance(mv, dict)] \
        if isinstance(meter_value, list) else []


def _in_order(e: Evse, t: float, what: str) -> None:
    if t < e.last_time:
        raise RefusedError("PropertyConstraintViolation", "out_of_order",
                           f"{what} at {format_time(t)} is older than the connector's last message")
    e.last_time = t


def _wh(value: object, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value <= 1e12:
        raise RefusedError("PropertyConstraintViolation", "bad_value", f"{what}: {value!r} Wh")
    return float(value) / 1000.0


# -- in ----------------------------------------------------------------------------------------------


def status_notification(site: Site, st: Station, connector_id: object, status: object, timestamp: object = None,
                        **_: object) -> None:
    if connector_id == 0:
        return  # the charge point as a whole: its connectors say their own
    e = st.evse(connector_id)
    t = e.last_time
    if timestamp is not None:
        t = parse_time(timestamp)
        _in_order(e, t, "StatusNotification")
    if status in OUT_OF_SERVICE and e.tx_id is not None:
        e.out_of_service = True
    else:
        e.occupied, e.out_of_service = status in PLUGGED, False
        e.loop.state(status if isinstance(status, str) else None)
    if e.ev_id is not None:
        site.refresh(e, t)


def start_transaction(site: Site, st: Station, connector_id: object, id_tag: object, meter_start: object,
                      timestamp: object, **_: object) -> int:
    """A transaction begins: the id the central system gives it (the TxProfile's transactionId)."""
    e = st.evse(connector_id)
    t = parse_time(timestamp)
    _in_order(e, t, "StartTransaction")
    samples = {"register_kwh": _wh(meter_start, "meterStart")}
    tx = site.next_transaction_id()
    site.begin(e, str(tx), t, id_tag if isinstance(id_tag, str) else None, samples)
    site.meter(e, samples, t)
    site.refresh(e, t)
    return tx


def stop_transaction(site: Site, st: Station, meter_stop: object, timestamp: object, transaction_id: object,
                     transaction_data: object = None, **_: object) -> Evse | None:
    """The transaction ends; the connector it ran on (None: one the gateway never knew, answered all the same)."""
    t = parse_time(timestamp)
    e = next((c for c in st.evses.values() if c.tx_id == str(transaction_id)), None)
    if e is None:
        return None
    _in_order(e, t, "StopTransaction")
    samples = read_samples(transaction_data, st.entry) | {"register_kwh": _wh(meter_stop, "meterStop")}
    site.meter(e, samples, t)
    ev = site.evs.get(e.ev_id) if e.ev_id is not None else None
    site.end(e, t)
    if ev is not None:
        ev.changed = True
    return e


def meter_values(site: Site, st: Station, connector_id: object, meter_value: object, transaction_id: object = None,
                 **_: object) -> None:
    if connector_id == 0:
        return  # the charge point's main meter: not an EV's
    e = st.evse(connector_id)
    times = _times(meter_value)
    t = max(times) if times else e.last_time
    samples = read_samples(meter_value, st.entry)
    _in_order(e, t, "MeterValues")
    if transaction_id is not None and e.tx_id != str(transaction_id):
        # A transaction the gateway never saw start (it restarted): taken up where it is.
        site.begin(e, str(transaction_id), t, None, samples)
    site.meter(e, samples, t)
    if e.ev_id is not None:
        site.refresh(e, t)


def data_transfer(site: Site, st: Station, vendor_id: object, message_id: object = None, data: object = None,
                  **_: object) -> str:
    """The evfleet extension (its numbers taken as they are); any other vendor: UnknownVendorId, as 1.6 says."""
    if vendor_id != VENDOR:
        return "UnknownVendorId"
    if message_id != EXTENSION_MESSAGE:
        return "UnknownMessageId"
    try:
        fields = json.loads(data) if isinstance(data, str) else None
    except ValueError:
        fields = None
    if not isinstance(fields, dict):
        raise RefusedError("PropertyConstraintViolation", "bad_value", "DataTransfer data: not a JSON object")
    e = st.evse(fields.get("connectorId"))
    snake = camel_to_snake_case(fields)
    ext = extension_fields(snake)
    if "departure" in snake:
        dep = snake["departure"]
        if isinstance(dep, bool) or not isinstance(dep, int | float) or not 0 <= dep <= MAX_TIME_S:
            raise RefusedError("PropertyConstraintViolation", "bad_value", f"departure {dep!r}")
        e.departure = float(dep)
        e.assumed.discard("departure")
    e.exact.update(ext)
    if e.ev_id is not None:
        site.refresh(e, e.last_time)
    return "Accepted"


# -- out ---------------------------------------------------------------------------------------------


def _schedule(entry: OcppStation, power_kw: float, unit: str) -> dict:
    return {"charging_rate_unit": unit, "charging_schedule_period": [period(entry, power_kw, unit)]}


def tx_profile(e: Evse, power_kw: float, valid_until: float) -> dict:
    """SetChargingProfile for the connector's transaction: a TxProfile with its id, one per connector, reused."""
    st = e.station
    return {"connector_id": e.evse_id, "cs_charging_profiles": {
        "charging_profile_id": TX_PROFILE_BASE + e.evse_id, "transaction_id": int(e.tx_id or 0), "stack_level": 0,
        "charging_profile_purpose": "TxProfile", "charging_profile_kind": "Relative",
        "valid_to": format_time(valid_until), "charging_schedule": _schedule(st.entry, power_kw, st.rate_unit)}}


def default_profile(site: Site, st: Station) -> dict:
    """The TxDefaultProfile of boot on connector 0 (every connector, every transaction): the fail-safe."""
    return {"connector_id": 0, "cs_charging_profiles": {
        "charging_profile_id": TX_DEFAULT_ID, "stack_level": 0, "charging_profile_purpose": "TxDefaultProfile",
        "charging_profile_kind": "Relative", "charging_schedule": _schedule(st.entry, site.fail_safe_kw(st),
                                                                          st.rate_unit)}}


def max_profile(st: Station) -> dict | None:
    """The ChargePointMaxProfile on connector 0 where the station's own limit is configured (else None)."""
    limit = st.entry.station_limit_kw
    if limit is None:
        return None
    sched = _schedule(st.entry, limit, st.rate_unit) | {"start_schedule": SINCE_EVER}
    return {"connector_id": 0, "cs_charging_profiles": {
        "charging_profile_id": MAX_PROFILE_ID, "stack_level": 0, "charging_profile_purpose": "ChargePointMaxProfile",
        "charging_profile_kind": "Absolute", "charging_schedule": sched}}


def clear_profile(e: Evse) -> dict:
    """ClearChargingProfile of the TxProfile evfleet set on the connector (its transaction has ended)."""
    return {"id": TX_PROFILE_BASE + e.evse_id}


def allowed_units(value: object) -> frozenset[str] | None:
    """ChargingScheduleAllowedChargingRateUnit ("Current", "Power", both comma-separated) as {"A", "W"}."""
    if not isinstance(value, str):
        return None
    out = {{"current": "A", "a": "A", "power": "W", "w": "W"}.get(v.strip().lower(), "") for v in value.split(",")}
    out.discard("")
    return frozenset(out) or None
