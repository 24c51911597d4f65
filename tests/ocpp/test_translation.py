"""OCPP → evfleet without a network: the simulated stations' own OCPP calls (2.0.1, and 1.6J through `v16.py`), fed
to the gateway's `Site`, give the simulator's statuses — to the bit with the evfleet extension (customData, or 1.6's
DataTransfer), and within what OCPP's standard fields can carry without it (docs/ocpp.md, "Lockstep")."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from ocpp.charge_point import camel_to_snake_case, remove_nones, serialize_as_dict, snake_to_camel_case

from common.model.config import Config
from common.wire.columns import EVStatusColumns
from common.wire.messages import decode, pack
from services.charger_sim.ocpp import OcppFleet, OcppSimOptions
from services.charger_sim.service import Stations
from services.ocpp_gateway import v16
from services.ocpp_gateway.config import GatewayConfig, OcppStation
from services.ocpp_gateway.site import RefusedError, Site, format_time, kw_of, limit_of, parse_time

HANDLERS = {"StatusNotification": "status_notification", "TransactionEvent": "transaction_event",
            "MeterValues": "meter_values", "NotifyEVChargingNeeds": "charging_needs"}
HANDLERS_16 = {"StatusNotification": v16.status_notification, "StartTransaction": v16.start_transaction,
               "MeterValues": v16.meter_values, "StopTransaction": v16.stop_transaction,
               "DataTransfer": v16.data_transfer}


def as_received(payload: object) -> dict:
    """A payload as the `ocpp` package hands it to a CSMS handler (camelCase on the wire, then snake_case)."""
    return camel_to_snake_case(snake_to_camel_case(remove_nones(serialize_as_dict(payload))))


def handle(site: Site, version: str, station_id: str, payload: object) -> object:
    """One OCPP call of a simulated station, handed to the gateway's handler of its version; what it answers."""
    station = site.station(station_id)
    station.version = version
    name, kwargs = type(payload).__name__, as_received(payload)
    if version == "1.6":
        return HANDLERS_16[name](site, station, **kwargs)
    return getattr(site, HANDLERS[name])(station, **kwargs)


def run_day(exact: bool, evs: int = 12, seed: int = 3, steps: int = 144, version: str = "2.0.1"):
    """Yield (sim statuses, gateway batch, site) per step of one day, everyone charging at full power."""
    st = Stations(Config().with_overrides(seed=seed).with_fleet_size(evs))
    fleet = OcppFleet(st, OcppSimOptions(exact=exact, version=version))
    for sid in fleet.station_ids():
        fleet.add_station(sid, None)  # no socket: the calls are handed over directly
    site = Site(GatewayConfig(allow_unknown=True, station=OcppStation(id="default", modulating=False)))
    for k in range(steps):
        st.fleet.advance_events()
        for msgs in fleet.messages():
            for cp, payload, then in msgs:
                out = handle(site, version, cp.id, payload() if callable(payload) else payload)
                if then is not None:  # 1.6 StartTransaction: the transactionId the gateway gave
                    then(SimpleNamespace(transaction_id=out))
        batch = decode(pack(site.columns(k + 1, st.clock.step_epoch(k), "ocpp")), EVStatusColumns)
        yield st.status_fields(0), batch, site
        site.published()
        fleet.charge()


def _by_ev(batch: EVStatusColumns) -> dict[str, dict]:
    names = ("plugged", "departure", "energy_needed_kwh", "energy_to_full_kwh", "power_kw", "max_power_kw",
             "min_power_kw", "modulating", "soc")
    cols = {n: batch.column(n) for n in names}
    return {e: {n: cols[n][i] for n in names} | {"station_id": batch.station_id[i]} for i, e in enumerate(batch.ev_id)}


@pytest.mark.parametrize("version", ["2.0.1", "1.6"])
def test_with_the_extension_the_gateway_reports_the_simulators_statuses_to_the_bit(version):
    seen_departures, site = 0, None
    for k, (sim, batch, site) in enumerate(run_day(exact=True, version=version)):  # noqa: B007 - the last is read
        got = _by_ev(batch)
        assert batch.ev_id == sorted(batch.ev_id)  # the aggregator's slots come out in id order
        for s in sim:
            g = got[s["ev_id"]]
            assert (bool(g["plugged"]), g["station_id"]) == (s["plugged"], s["station_id"]), (k, s["ev_id"])
            for name in ("energy_needed_kwh", "power_kw"):
                assert g[name] == s[name], (k, s["ev_id"], name)
            if s["plugged"]:
                for name in ("departure", "energy_to_full_kwh", "max_power_kw", "min_power_kw"):
                    assert g[name] == s[name], (k, s["ev_id"], name)
                assert bool(g["modulating"]) == s["modulating"]
                assert g["soc"] == pytest.approx(s["soc"], abs=1e-12)
            else:
                seen_departures += 1
                assert math.isnan(g["departure"]) and math.isnan(g["energy_to_full_kwh"])
    assert seen_departures > 0  # the day had EVs on the road
    assert site is not None and site.assumed == {}  # the extension said everything: nothing came from the configuration


def test_without_it_the_standard_fields_give_all_but_the_energies_exactly():
    worst_need = worst_full = 0.0
    for k, (sim, batch, _) in enumerate(run_day(exact=False)):
        got = _by_ev(batch)
        for s in sim:
            g = got[s["ev_id"]]
            assert bool(g["plugged"]) == s["plugged"] and g["power_kw"] == s["power_kw"], (k, s["ev_id"])
            worst_need = max(worst_need, abs(g["energy_needed_kwh"] - s["energy_needed_kwh"]))
            if s["plugged"]:
                assert g["departure"] == s["departure"] and g["max_power_kw"] == s["max_power_kw"]
                worst_full = max(worst_full, abs(g["energy_to_full_kwh"] - s["energy_to_full_kwh"]))
    # energyAmount is an integer of Wh: half a Wh at plug-in, then the meter's register differences.
    assert 0 < worst_need <= 0.0005 + 1e-9
    assert worst_full <= 1e-9  # evEnergyCapacity (Wh, 16.67 kWh exactly) × (1 − metered SoC)


def test_limits_times_and_refusals():
    w, a = OcppStation(id="w"), OcppStation(id="a", rate_unit="A", phases=3)
    assert limit_of(w, 5.0) == 5000.0 and kw_of(w, 5000.0) == 5.0
    assert limit_of(a, 11.04) == 16.0 and kw_of(a, 16.0) == pytest.approx(11.04)
    assert limit_of(w, 3.33333) == 3333.3  # one decimal at most
    t = 1585724400.0
    assert format_time(t) == "2020-04-01T07:00:00Z" and parse_time(format_time(t)) == t
    assert parse_time("2020-04-01T00:00:00-07:00") == t and parse_time(format_time(t + 0.25)) == t + 0.25
    for bad in ("yesterday", 12, "2020-13-01T00:00:00Z"):
        with pytest.raises(RefusedError):
            parse_time(bad)
    site = Site(GatewayConfig(stations=[w]))
    st = site.station("w")
    st.connected = True
    assert site.station("nobody") is None
    ev = {"event_type": "Started", "timestamp": "2020-04-01T07:00:00Z", "trigger_reason": "CablePluggedIn",
          "seq_no": 0, "transaction_info": {"transaction_id": "t1"}, "evse": {"id": 1},
          "id_token": {"id_token": "ev-1"}}
    site.transaction_event(st, **ev)
    with pytest.raises(RefusedError) as replay:
        site.transaction_event(st, **ev)
    assert replay.value.reason == "out_of_sequence"
    with pytest.raises(RefusedError) as stale:
        site.transaction_event(st, **ev | {"seq_no": 1, "timestamp": "2020-04-01T06:00:00Z", "event_type": "Updated"})
    assert stale.value.reason == "out_of_order"
    # A plain AC station without ISO 15118 needs: the configured defaults, flagged as assumed.
    row = _by_ev(decode(pack(site.columns(1, t, "gw")), EVStatusColumns))["ev-1"]
    assert row["energy_needed_kwh"] == 10.0 and math.isnan(row["departure"]) and bool(row["plugged"])
    assert site.assumed == {"energy": 1}
    # The TxProfile: the EV's transaction, one id per EVSE, validTo = the command's expiry; a repeat is not sent.
    evse, prof = site.profile_for("ev-1", 6.0, t + 1500)
    p = prof["charging_profile"]
    assert (prof["evse_id"], p["transaction_id"], p["valid_to"], p["charging_profile_purpose"]) == \
        (1, "t1", "2020-04-01T07:25:00Z", "TxProfile")
    evse.sent = (6.0, t + 1500)
    assert site.profile_for("ev-1", 6.0, t + 1500) is None
    assert site.profile_for("ev-1", 6.0, t + 2700) is not None  # longer: re-sent before the first lapses
    assert site.default_profile(st)["charging_profile"]["charging_schedule"][0]["charging_schedule_period"] == \
        [{"start_period": 0, "limit": 11000.0}]
    assert np.isfinite(limit_of(w, 0.0))
