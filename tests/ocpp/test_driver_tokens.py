"""The transaction's id token is the driver of its EV's statuses (2.0.1 idToken, 1.6 idTag): the simulated stations
send a replay's user ids as their tokens (one longer than the protocol allows as its stable hash), and the
gateway's batch carries them as `driver_id` while the transaction lasts, hashed where a token is not a wire id."""

from __future__ import annotations

from dataclasses import replace
from datetime import datetime
from types import SimpleNamespace

import numpy as np
import pytest

from common.model.config import parse_config
from common.model.driver_ids import driver_key
from common.model.sessions import resolve_sessions
from common.wire.columns import EVStatusColumns
from common.wire.messages import decode, pack
from services.charger_sim.ocpp import OcppFleet, OcppSimOptions
from services.charger_sim.ocpp_station import ID_TOKEN_MAX
from services.charger_sim.service import Stations
from services.ocpp_gateway import v16
from services.ocpp_gateway.config import GatewayConfig, OcppStation
from services.ocpp_gateway.site import Site, format_time
from tests.ocpp.test_translation import handle
from tests.sessions_data import LA, generate, with_users, write_csv

LONG = "driver-" + "x" * 40  # beyond both protocols' limits
T0 = 1.7e9


def _batch(site: Site, t: float = T0) -> EVStatusColumns:
    return decode(pack(site.columns(1, t, "ocpp")), EVStatusColumns)


@pytest.mark.parametrize("version", ["2.0.1", "1.6"])
def test_a_replays_drivers_reach_the_gateways_batch_as_the_simulator_reports_them(version, tmp_path):
    sessions = with_users(generate(start=datetime(2020, 5, 4, tzinfo=LA), days=1, stations=4, seed=5))
    sessions[1] = replace(sessions[1], user=LONG)
    path = write_csv(tmp_path / "s.csv.gz", sessions)
    cfg = resolve_sessions(parse_config({"fleet": {"source": "sessions", "sessions_file": str(path)}}))
    st = Stations(cfg)
    fleet = OcppFleet(st, OcppSimOptions(version=version))
    for sid in fleet.station_ids():
        fleet.add_station(sid, None)
    site = Site(GatewayConfig(allow_unknown=True, ev_id="evse"))
    seen: set = set()
    for k in range(144):
        st.fleet.advance_events()
        for msgs in fleet.messages():
            for cp, payload, then in msgs:
                payload = payload() if callable(payload) else payload
                token = getattr(payload, "id_tag", None) or (getattr(payload, "id_token", None) or {}).get("id_token")
                assert token is None or len(token) <= ID_TOKEN_MAX[version]  # what a real gateway's schema takes
                out = handle(site, version, cp.id, payload)
                if then is not None:
                    then(SimpleNamespace(transaction_id=out))
        if site.evs:
            batch = _batch(site, st.clock.step_epoch(k))
            rep = st.fleet.report()
            want = {f"work-{st.ids[i]}-1": driver_key(rep.driver_id[i], ID_TOKEN_MAX[version])
                    if rep.plugged[i] else None for i in range(st.n)}
            got = dict(zip(batch.ev_id, batch.driver_id or [None] * len(batch.ev_id), strict=True))
            assert got == {e: want[e] for e in got}, k
            seen |= set(got.values())
        fleet.charge()
    long_key = driver_key(LONG, ID_TOKEN_MAX[version])
    assert long_key in seen and len(long_key) <= ID_TOKEN_MAX[version]
    assert "000000001" in seen  # ACN's digits as they are


def _tx201(site: Site, event: str, seq: int, token: str | None, state: str = "Charging", t: float = T0) -> None:
    st = site.station("cs")
    site.transaction_event(st, event_type=event, timestamp=format_time(t), trigger_reason="Authorized",
                           seq_no=seq, transaction_info={"transaction_id": "tx-1", "charging_state": state},
                           evse={"id": 1, "connector_id": 1},
                           id_token=None if token is None else {"id_token": token, "type": "ISO14443"})


def _driver(site: Site) -> str | None:
    b = _batch(site)
    return None if b.driver_id is None else b.driver_id[b.ev_id.index("cs-1")]


def test_201_the_transactions_token_is_the_driver_while_it_lasts():
    site = Site(GatewayConfig(stations=[OcppStation(id="cs")], ev_id="evse"))
    _tx201(site, "Started", 0, None, state="EVConnected")  # plugged in before the card
    assert _driver(site) is None
    _tx201(site, "Updated", 1, "04A2B3C4D5E6F7", t=T0 + 5)  # the card, after plug-in
    assert _driver(site) == "04a2b3c4d5e6f7"  # in lower case: tokens are case-insensitive
    _tx201(site, "Updated", 2, "another", t=T0 + 10)  # the transaction's driver stands
    assert _driver(site) == "04a2b3c4d5e6f7"
    _tx201(site, "Ended", 3, None, state="Idle", t=T0 + 20)
    assert _driver(site) is None  # unplugged: null
    for token, driver in [("DE*ABC*C123456*7", driver_key("DE*ABC*C123456*7")), ("", None), ("tok-2", "tok-2")]:
        site = Site(GatewayConfig(stations=[OcppStation(id="cs")], ev_id="evse"))
        _tx201(site, "Started", 0, token)
        assert _driver(site) == driver, token
    assert driver_key("DE*ABC*C123456*7").startswith("h-")


def test_16_the_id_tag_is_the_driver_of_the_transaction():
    site = Site(GatewayConfig(stations=[OcppStation(id="cs")]))
    st = site.station("cs")
    st.version = "1.6"
    tx = v16.start_transaction(site, st, connector_id=1, id_tag="TAG-17", meter_start=0, timestamp=format_time(T0))
    b = _batch(site)
    assert b.ev_id == ["tag-17"] and b.driver_id == ["tag-17"]  # id_token mode: the tag is the EV and the driver
    v16.stop_transaction(site, st, meter_stop=1000, timestamp=format_time(T0 + 60), transaction_id=tx)
    assert _batch(site).driver_id is None
    site = Site(GatewayConfig(stations=[OcppStation(id="cs")], ev_id="evse"))
    st = site.station("cs")
    v16.start_transaction(site, st, connector_id=1, id_tag="", meter_start=0, timestamp=format_time(T0))
    assert _batch(site).driver_id is None  # an empty idTag (a replay's session without a driver) names none


def test_a_token_is_one_driver_and_one_ev_in_either_case():
    """OCPP's id tokens are case-insensitive (1.6 idTag CiString20Type, 2.0.1 idToken): a card listed in upper case
    and read in lower case is the listed card, and one card read in two cases by two stations is one EV."""
    cfg = GatewayConfig(stations=[OcppStation(id="a"), OcppStation(id="b")],
                        id_tokens={"04A2B3C4": {"ev_id": "car-1", "energy_kwh": 7.0}})
    site = Site(cfg)
    st = site.station("a")
    st.version = "1.6"
    v16.start_transaction(site, st, connector_id=1, id_tag="04a2b3c4", meter_start=0, timestamp=format_time(T0))
    b = _batch(site)
    assert b.ev_id == ["car-1"] and b.driver_id == ["04a2b3c4"]
    assert np.frombuffer(b.energy_needed_kwh, "<f8")[0] == pytest.approx(7.0)  # the listed card's assumption
    site = Site(cfg)
    for sid, token, t in (("a", "0A1B2C3D", T0), ("b", "0a1b2c3d", T0 + 600)):
        st = site.station(sid)
        site.transaction_event(st, event_type="Started", timestamp=format_time(t), trigger_reason="Authorized",
                               seq_no=0, transaction_info={"transaction_id": f"tx-{sid}", "charging_state": "Charging"},
                               evse={"id": 1, "connector_id": 1}, id_token={"id_token": token, "type": "ISO14443"})
    b = _batch(site, T0 + 600)
    assert b.ev_id == ["0a1b2c3d"] and b.station_id == ["b"]  # the EV moved to b: one EV, not two
    assert driver_key("DE*ABC*C123456*7") == driver_key("de*abc*c123456*7")
    with pytest.raises(ValueError, match="are one token"):
        GatewayConfig(id_tokens={"AB12": {}, "ab12": {}})
