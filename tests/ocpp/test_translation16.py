"""OCPP 1.6J → evfleet without a network, and the closed loop judged on the gateway's state machine (the simulated
charge points' day is `test_translation.py`'s, both versions): 1.6 input read by the standard, the payloads a 1.6
charge point is sent, and a station that draws beyond its limit, or an EV that takes nothing, flagged on the batch
and cleared when it does as told again (docs/ocpp.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.wire.columns import EVStatusColumns
from common.wire.messages import decode, pack
from services.ocpp_gateway import v16
from services.ocpp_gateway.config import ClosedLoop, GatewayConfig, OcppStation
from services.ocpp_gateway.site import RefusedError, Site, format_time

T0 = 1585724400.0  # 2020-04-01T07:00:00Z
W_EVERY = 60.0  # the tests' metering interval


def plugged_station(rule: ClosedLoop | None = None, need_kwh: float = 20.0, **entry: object) -> tuple[Site, object]:
    """A 1.6 charge point with one transaction (11 kW max, A limits), the default 11 kW accepted at boot."""
    site = Site(GatewayConfig(stations=[OcppStation(id="cs", **entry)], closed_loop=rule or ClosedLoop(),
                              defaults={"energy_kwh": need_kwh}))
    st = site.station("cs")
    st.version, st.connected, st.allowed_units = "1.6", True, frozenset({"A"})
    site.default_accepted(st, None)
    tx = v16.start_transaction(site, st, connector_id=1, id_tag="ev-1", meter_start=0,
                               timestamp=format_time(T0))
    v16.status_notification(site, st, connector_id=1, error_code="NoError", status="Charging",
                            timestamp=format_time(T0))
    return site, tx


def meter(site: Site, k: int, kw: float, phases: str = "power") -> dict:
    """MeterValues of the k-th interval after T0; the EV's row in the batch that follows."""
    t = format_time(T0 + k * W_EVERY)
    if phases == "power":
        samples = [{"value": f"{kw * 1000:.1f}", "measurand": "Power.Active.Import", "unit": "W"}]
    else:  # only currents per phase, as many A-only chargers send
        samples = [{"value": f"{kw * 1000 / 690:.3f}", "measurand": "Current.Import", "phase": p, "unit": "A"}
                   for p in ("L1", "L2", "L3")]
    v16.meter_values(site, site.station("cs"), connector_id=1, meter_value=[{"timestamp": t, "sampled_value":
                                                                              samples}])
    b = decode(pack(site.columns(k, T0 + k * W_EVERY, "gw")), EVStatusColumns)
    return {"not_following": bool(b.column("not_following")[0]), "not_drawing": bool(b.column("not_drawing")[0]),
            "power_kw": float(b.column("power_kw")[0]), "columns": b.not_following is not None}


def command(site: Site, k: int, kw: float, lasting: float = 1500.0) -> None:
    e = site.to_send("ev-1", kw, T0 + k * W_EVERY + lasting)
    site.accepted(e, kw, T0 + k * W_EVERY + lasting, None)


def test_a_station_that_draws_beyond_its_limit_is_flagged_in_two_intervals_and_cleared_when_it_follows():
    site, _ = plugged_station()
    assert meter(site, 1, 11.0) == {"not_following": False, "not_drawing": False, "power_kw": 11.0, "columns": False}
    command(site, 1, 0.0)  # told 0 kW after the reading of interval 1
    assert not meter(site, 2, 11.0, phases="current")["not_following"]  # one interval beyond: not yet
    e = site.evs["ev-1"].evse
    site.accepted(e, 0.0, T0 + 7200, T0 + 2.5 * W_EVERY)  # the same limit re-sent live, a later validTo: it goes on
    row = meter(site, 3, 11.0)
    assert row["not_following"] and row["columns"]  # two in a row: flagged, on the wire
    assert site.flagged == {"not_following": 1}
    assert meter(site, 4, 0.3)["not_following"] is False  # within the tolerance (0.5 kW): it follows again
    command(site, 4, 5.0)
    assert not meter(site, 5, 5.4)["not_following"] and not meter(site, 6, 5.4)["not_following"]  # 5.4 ≤ 5 + 0.5


def test_a_reading_whose_interval_began_before_the_profile_is_not_judged():
    site, _ = plugged_station(rule=ClosedLoop(intervals=1))
    meter(site, 1, 11.0)
    e = site.to_send("ev-1", 0.0, T0 + 3600)
    site.accepted(e, 0.0, T0 + 3600, T0 + 1.5 * W_EVERY)  # live: accepted halfway through interval 2
    assert not meter(site, 2, 11.0)["not_following"]  # (1, 2] began under the default: not judged
    assert meter(site, 3, 11.0)["not_following"]


def test_after_validto_the_default_is_the_limit_in_force():
    site, _ = plugged_station(rule=ClosedLoop(intervals=1))
    command(site, 0, 0.0, lasting=90.0)  # lapses at T0 + 90 s, within interval 2
    assert meter(site, 1, 0.0) == {"not_following": False, "not_drawing": False, "power_kw": 0.0, "columns": False}
    assert not meter(site, 2, 11.0)["not_following"]  # straddles validTo: not judged
    assert not meter(site, 3, 11.0)["not_following"]  # the 11 kW default: followed


def test_suspended_ev_and_an_idle_meter_make_an_ev_not_drawing_until_it_draws():
    site, _ = plugged_station()
    st = site.station("cs")
    command(site, 0, 11.0)
    v16.status_notification(site, st, connector_id=1, error_code="NoError", status="SuspendedEV",
                            timestamp=format_time(T0 + 30))
    assert meter(site, 1, 0.0)["not_drawing"]  # the station says so: at once
    command(site, 1, 0.0)  # the aggregator counts no more on it, offers nothing:
    v16.status_notification(site, st, connector_id=1, error_code="NoError", status="SuspendedEVSE",
                            timestamp=format_time(T0 + 90))
    assert meter(site, 2, 0.0)["not_drawing"]  # … SuspendedEVSE tells nothing of the EV: still flagged
    v16.status_notification(site, st, connector_id=1, error_code="NoError", status="Charging",
                            timestamp=format_time(T0 + 150))
    assert not meter(site, 3, 0.0)["not_drawing"]  # Charging again clears it
    command(site, 3, 11.0)
    assert not meter(site, 4, 0.05)["not_drawing"]  # ≈ 0 under 11 kW once: not yet
    assert meter(site, 5, 0.05)["not_drawing"]  # twice: the meter says it
    assert not meter(site, 6, 7.0)["not_drawing"]  # it draws: cleared
    assert site.flagged == {"not_drawing": 2}


def test_a_meter_flag_is_lifted_after_the_recheck_and_a_full_ev_is_never_not_drawing():
    site, _ = plugged_station(rule=ClosedLoop(recheck_s=4 * W_EVERY))
    command(site, 0, 11.0)
    meter(site, 1, 0.0)
    assert meter(site, 2, 0.0)["not_drawing"]
    command(site, 2, 0.0)
    assert meter(site, 5, 0.0)["not_drawing"]  # 3 intervals since it was flagged
    assert not meter(site, 6, 0.0)["not_drawing"]  # 4: tried again
    full, _ = plugged_station(need_kwh=0.0)
    command(full, 0, 11.0)
    v16.status_notification(full, full.station("cs"), connector_id=1, error_code="NoError", status="SuspendedEV",
                            timestamp=format_time(T0 + 30))
    assert not meter(full, 1, 0.0)["not_drawing"] and not meter(full, 2, 0.0)["not_drawing"]


def test_the_closed_loop_can_be_switched_off():
    site, _ = plugged_station(rule=ClosedLoop(enabled=False))
    command(site, 0, 0.0)
    assert not any(meter(site, k, 11.0)["not_following"] for k in range(1, 5))


def test_the_payloads_a_16_charge_point_is_sent():
    site, tx = plugged_station(station_limit_kw=22.0, phases=3)
    st = site.station("cs")
    e = site.to_send("ev-1", 7.0, T0 + 1500)
    p = v16.tx_profile(e, 7.0, T0 + 1500)
    prof = p["cs_charging_profiles"]
    assert (p["connector_id"], prof["transaction_id"], prof["charging_profile_purpose"], prof["stack_level"]) == \
        (1, tx, "TxProfile", 0)
    assert prof["charging_schedule"] == {"charging_rate_unit": "A", "charging_schedule_period": [
        {"start_period": 0, "limit": 10.1, "number_phases": 3}]}  # 7 kW / (230 V × 3) per phase
    assert prof["valid_to"] == format_time(T0 + 1500)
    default = v16.default_profile(site, st)
    assert (default["connector_id"], default["cs_charging_profiles"]["charging_profile_purpose"]) == \
        (0, "TxDefaultProfile")
    cap = v16.max_profile(st)
    assert cap["connector_id"] == 0 and cap["cs_charging_profiles"]["charging_profile_kind"] == "Absolute"
    assert cap["cs_charging_profiles"]["charging_schedule"]["charging_schedule_period"][0]["limit"] == 31.9
    assert v16.clear_profile(e) == {"id": 101}
    st.allowed_units = v16.allowed_units("Current,Power")
    assert st.rate_unit == "W" and v16.tx_profile(e, 7.0, T0)["cs_charging_profiles"]["charging_schedule"][
        "charging_schedule_period"] == [{"start_period": 0, "limit": 7000.0}]
    st.allowed_units = v16.allowed_units("Current")
    assert st.rate_unit == "A"
    assert v16.max_profile(site.station("cs").__class__(OcppStation(id="x"))) is None
    # The station's own limit caps what the aggregator is told the connector can take.
    b = decode(pack(site.columns(1, T0, "gw")), EVStatusColumns)
    assert float(b.column("max_power_kw")[0]) == 11.0


def test_16_input_is_read_by_the_standard_and_refused_where_wrong():
    site, tx = plugged_station()
    st = site.station("cs")
    assert v16.meter_values(site, st, connector_id=0, meter_value=[]) is None  # the main meter: not an EV's
    with pytest.raises(RefusedError) as bad:
        v16.meter_values(site, st, connector_id=1, meter_value=[{"timestamp": format_time(T0 + 60), "sampled_value": [
            {"value": "eleven", "measurand": "Power.Active.Import", "unit": "W"}]}])
    assert (bad.value.code, bad.value.reason) == ("TypeConstraintViolation", "bad_value")
    with pytest.raises(RefusedError) as older:
        v16.status_notification(site, st, connector_id=1, error_code="NoError", status="Charging",
                                timestamp=format_time(T0 - 60))
    assert older.value.reason == "out_of_order"
    with pytest.raises(RefusedError) as unit:
        v16.meter_values(site, st, connector_id=1, meter_value=[{"timestamp": format_time(T0 + 60), "sampled_value": [
            {"value": "50", "measurand": "SoC", "unit": "W"}]}])
    assert unit.value.reason == "bad_unit"
    signed = [{"timestamp": format_time(T0 + 60), "sampled_value": [
        {"value": "c2lnbmVk", "format": "SignedData", "measurand": "Power.Active.Import"},
        {"value": "3.5", "measurand": "Power.Active.Import", "unit": "kW", "phase": "L1-N"},
        {"value": "3.5", "measurand": "Power.Active.Import", "unit": "kW", "phase": "L2-N"}]}]
    v16.meter_values(site, st, connector_id=1, meter_value=signed, transaction_id=tx)
    assert site.evs["ev-1"].power == 7.0  # the phases summed, the signed value skipped
    assert v16.data_transfer(site, st, vendor_id="com.acme", message_id="x", data="{}") == "UnknownVendorId"
    assert v16.data_transfer(site, st, vendor_id="org.evfleet", message_id="x") == "UnknownMessageId"
    with pytest.raises(RefusedError):
        v16.data_transfer(site, st, vendor_id="org.evfleet", message_id="EVStatus", data="[1]")
    # StopTransaction: the stay ends with what it lacked; an unknown transaction is answered all the same.
    assert v16.stop_transaction(site, st, meter_stop=5000, timestamp=format_time(T0 + 120), transaction_id=tx) \
        is not None
    ev = site.evs["ev-1"]
    assert not ev.plugged and ev.needed == pytest.approx(15.0) and math.isnan(ev.departure)
    assert v16.stop_transaction(site, st, meter_stop=0, timestamp=format_time(T0 + 180), transaction_id=1) is None
    assert site.next_transaction_id() == tx + 1
    assert np.isfinite(site.fail_safe_kw(st))
