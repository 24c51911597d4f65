"""What the gateway knows of its stations and EVs, and the translation both ways (no network here).

OCPP in (the payloads as the `ocpp` package hands them to handlers: snake_case keys) → one record per
EV → `EVStatusColumns` fields. A charge command → a TxProfile for the EVSE that hosts the EV's ongoing
transaction. The mapping is docs/ocpp.md's; what is refused raises `RefusedError` with the CALLERROR code
the spec asks for, and the caller answers with it (the message never reaches the bus).

The state machine (stations, EVSEs or connectors, transactions, EVs, the batch, the closed loop of
`follow.py`) is one for both OCPP versions; the OCPP 2.0.1 messages are read here (`Site.transaction_event`
…), the 1.6J ones in `v16.py`, which calls the same `begin` / `meter` / `refresh` / `end`. An OCPP 1.6
connector is an `Evse` here (one connector per EVSE, connectorId = evseId).

The evfleet vendor extension: a station may add `customData` `{"vendorId": "org.evfleet", ...}` with
`energyNeededKwh`, `energyToFullKwh`, `maxPowerKw`, `minPowerKw`, `modulating` (OCPP 2.0.1 allows
customData on every message). The simulated stations do, because the standard fields cannot carry
the simulator's numbers exactly (energyAmount is an integer of Wh, evMaxCurrent of A); a real station
does not, and the standard fields are used.

A transaction's id token (2.0.1 `idToken.idToken`, from Started or the first event that has one; 1.6
`idTag`) is its driver, `driver_id` of the EV's statuses while plugged: the token where it is a valid wire
id, else its stable hash (an eMAID's `*`, a non-ASCII token: `common.model.driver_ids`); an empty one (2.0.1
NoAuthorization) names none.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from zoneinfo import ZoneInfo

import numpy as np

from common.model.driver_ids import driver_key, token_key
from common.wire.columns import f64_bytes, u8_bytes
from common.wire.messages import MAX_EV_KW, MAX_EV_KWH, MAX_TIME_S, valid_id
from services.ocpp_gateway.config import Assumptions, GatewayConfig, IdTokenEntry, OcppStation
from services.ocpp_gateway.follow import Loop

VENDOR = "org.evfleet"
TX_DEFAULT_ID = 1  # one TxDefaultProfile per station, on EVSE 0 (all EVSEs)
TX_PROFILE_BASE = 100  # TxProfile id = base + evseId: one id per EVSE, reused for every transaction (K01.FR.06)
PLUGGED_STATES = {"Charging", "EVConnected", "SuspendedEV", "SuspendedEVSE"}  # chargingState: an EV is connected
OUT_OF_SERVICE = {"Faulted", "Unavailable"}  # a connector that cannot deliver: its EV stays, at 0 kW max
NAN = float("nan")


class RefusedError(Exception):
    """An OCPP message that must be answered with a CALLERROR and kept off the bus."""

    def __init__(self, code: str, reason: str, description: str) -> None:
        super().__init__(description)
        self.code, self.reason = code, reason


def parse_time(text: object) -> float:
    """An OCPP dateTime (RFC 3339) as epoch seconds; a stamp without an offset is UTC."""
    if not isinstance(text, str):
        raise RefusedError("TypeConstraintViolation", "bad_time", f"not a dateTime: {text!r}")
    try:
        dt = datetime.fromisoformat(text.replace("z", "Z"))
    except ValueError:
        raise RefusedError("FormatViolation", "bad_time", f"not an RFC 3339 dateTime: {text[:40]!r}") from None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    t = dt.timestamp()
    if not 0 <= t <= MAX_TIME_S:
        raise RefusedError("PropertyConstraintViolation", "bad_time", f"dateTime out of range: {text[:40]!r}")
    return t


def format_time(epoch_s: float) -> str:
    """Epoch seconds as an OCPP dateTime (UTC, `Z`; milliseconds only when there are any)."""
    dt = datetime.fromtimestamp(epoch_s, UTC)
    if dt.microsecond:
        return dt.strftime("%Y-%m-%dT%H:%M:%S.") + f"{dt.microsecond // 1000:03d}Z"
    return dt.strftime("%Y-%m-%dT%H:%M:%SZ")


def _number(v: object, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise RefusedError("TypeConstraintViolation", "bad_value", f"{what}: not a number: {v!r}")
    return float(v)


_SCALE = {"W": 1e-3, "kW": 1.0, "Wh": 1e-3, "kWh": 1.0, "Percent": 1.0, "A": 1.0}
_NAMES = {"Power.Active.Import": "power_kw", "Energy.Active.Import.Register": "register_kwh", "SoC": "soc",
          "Current.Import": "current_a"}
_UNIT = {"power_kw": "W", "register_kwh": "Wh", "soc": "Percent", "current_a": "A"}  # each measurand's default
_PHASES = {"L1", "L2", "L3", "L1-N", "L2-N", "L3-N"}  # per-phase values summed (N and line-to-line ones skipped)


def reduce_samples(samples: list[tuple[str, str | None, object, str | None, int]],
                   entry: OcppStation) -> dict[str, float]:
    """The measurands evfleet reads (the latest sample of each), from (measurand, phase, value, unit,
    multiplier) of either OCPP version: `power_kw`, `register_kwh`, `soc` (0–1).

    `Power.Active.Import` (W, kW) is the station's total, or the sum of its phases where no total is sent;
    without any power, `Current.Import` (A) gives it: the phases' sum × `voltage_v` (a current without a
    phase: × `phases` too). A unit that does not fit its measurand is refused (`bad_unit`).
    """
    total: dict[str, float] = {}
    phased: dict[str, dict[str, float]] = {}
    for measurand, phase, raw, unit, mult in samples:
        name = _NAMES.get(measurand)
        if name is None or (phase is not None and (phase not in _PHASES or name in ("soc", "register_kwh"))):
            continue
        u = unit if unit is not None else _UNIT[name]
        if u not in _SCALE or (name == "soc") != (u == "Percent") or (name == "current_a") != (u == "A"):
            raise RefusedError("PropertyConstraintViolation", "bad_unit", f"{measurand} in {u!r}")
        value = _number(raw, measurand) * _SCALE[u] * (10.0 ** int(mult) if mult else 1.0)
        if name == "soc":
            value /= 100.0
            if not 0 <= value <= 1:
                raise RefusedError("PropertyConstraintViolation", "bad_value", f"SoC {value * 100:g} % out of 0–100")
        elif not 0 <= value <= (MAX_EV_KW if name == "power_kw" else 1e9):
            raise RefusedError("PropertyConstraintViolation", "bad_value", f"{measurand} {value:g} out of range")
        if phase is None:
            total[name] = value
        else:
            phased.setdefault(name, {})[phase[:2]] = value
    out = {k: v for k, v in total.items() if k != "current_a"}
    if "power_kw" not in out and "power_kw" in phased:
        out["power_kw"] = sum(phased["power_kw"].values())
    if "power_kw" not in out:
        volts = entry.voltage_v / 1000.0
        if "current_a" in phased:
            out["power_kw"] = sum(phased["current_a"].values()) * volts
        elif "current_a" in total:
            out["power_kw"] = total["current_a"] * volts * entry.phases
        if out.get("power_kw", 0.0) > MAX_EV_KW:
            raise RefusedError("PropertyConstraintViolation", "bad_value", f"Current.Import: {out['power_kw']:g} kW")
    return out


def read_samples(meter_value: object, entry: OcppStation) -> dict[str, float]:
    """`meterValue[].sampledValue[]` of either version: 2.0.1's numbers with `unitOfMeasure` (a power-of-ten
    `multiplier`), 1.6's strings with `unit` in the sample (signed data skipped)."""
    if not isinstance(meter_value, list):
        return {}
    out = []
    for mv in meter_value:
        for sv in (mv.get("sampled_value") or []) if isinstance(mv, dict) else []:
            if not isinstance(sv, dict) or sv.get("format") == "SignedData":
                continue
            measurand = sv.get("measurand", "Energy.Active.Import.Register")
            uom = sv.get("unit_of_measure")
            uom = uom if isinstance(uom, dict) else {"unit": sv.get("unit")}
            raw = sv.get("value")
            try:
                value: object = float(raw) if isinstance(raw, str) else raw
            except ValueError:
                raise RefusedError("TypeConstraintViolation", "bad_value",
                                   f"{measurand}: not a number: {str(raw)[:40]!r}") from None
            out.append((measurand, sv.get("phase"), value, uom.get("unit"), uom.get("multiplier", 0)))
    return reduce_samples(out, entry)


def _extension(custom: object) -> dict[str, float | bool]:
    """The evfleet customData fields, when the vendor is ours (anything else is ignored, as OCPP says)."""
    if not isinstance(custom, dict) or custom.get("vendor_id") != VENDOR:
        return {}
    return extension_fields(custom)


def extension_fields(custom: dict) -> dict[str, float | bool]:
    """The evfleet extension's numbers (snake_case keys; 2.0.1 customData, or 1.6 DataTransfer data)."""
    out: dict[str, float | bool] = {}
    for key, name in (("energy_needed_kwh", "need"), ("energy_to_full_kwh", "to_full"), ("max_power_kw", "max"),
                      ("min_power_kw", "min")):
        if key in custom:
            v = custom[key]
            if v is None and key == "energy_to_full_kwh":
                out[name] = NAN
                continue
            v = _number(v, f"customData.{key}")
            if not 0 <= v <= MAX_EV_KWH:
                raise RefusedError("PropertyConstraintViolation", "bad_value", f"customData.{key} {v:g} out of range")
            out[name] = v
    if "modulating" in custom:
        if not isinstance(custom["modulating"], bool):
            raise RefusedError("TypeConstraintViolation", "bad_value", "customData.modulating: not a boolean")
        out["modulating"] = custom["modulating"]
    return out


@dataclass
class EV:
    """One EV as the bus sees it (a row of the gateway's status batch)."""

    ev_id: str
    station_id: str
    plugged: bool = False
    departure: float = NAN
    needed: float = 0.0
    to_full: float = NAN
    power: float = 0.0
    max_kw: float = 0.0
    min_kw: float = 0.0
    modulating: bool = False
    soc: float = NAN
    driver_id: str | None = None  # the driver of the stay (its id token), while plugged
    not_following: bool = False  # the closed loop's flags (follow.py)
    not_drawing: bool = False
    evse: Evse | None = None  # where it is plugged now
    changed: bool = True


@dataclass
class Evse:
    """One EVSE of a station and its transaction."""

    station: Station
    evse_id: int
    occupied: bool = False  # StatusNotification: connector Occupied
    tx_id: str | None = None
    ev_id: str | None = None
    seq_no: int = -1
    started_at: float = NAN
    last_time: float = -math.inf
    register_kwh: float | None = None
    register0_kwh: float | None = None  # at the transaction's start (delivered = register − this)
    power_kw: float = 0.0
    soc: float = NAN
    # ISO 15118 needs (NotifyEVChargingNeeds), or None
    departure: float | None = None
    need_kwh: float | None = None
    need_at_kwh: float | None = None  # delivered when the needs came
    capacity_kwh: float | None = None
    ev_max_kw: float | None = None
    ev_min_kw: float | None = None
    exact: dict[str, float | bool] = field(default_factory=dict)  # the evfleet extension
    sent: tuple[float, float] | None = None  # the TxProfile (limit kW, validTo) the station holds for tx_id
    token: IdTokenEntry | None = None  # the transaction's id token, where the config lists it (its defaults)
    driver_id: str | None = None  # the transaction's id token as a driver id (`driver_key`), None: no token yet
    assumed: set[str] = field(default_factory=set)
    counted: set[str] = field(default_factory=set)  # … of which a batch has carried (counted once per stay)
    out_of_service: bool = False  # Faulted or Unavailable: it delivers nothing now
    loop: Loop = field(default_factory=Loop)  # the closed loop over the transaction

    def delivered(self) -> float:
        if self.register_kwh is None or self.register0_kwh is None:
            return 0.0
        return max(0.0, self.register_kwh - self.register0_kwh)


@dataclass
class Station:
    """A charging station the gateway knows (connected or not)."""

    entry: OcppStation
    evses: dict[int, Evse] = field(default_factory=dict)
    connected: bool = False
    booted: bool = False
    dropped_at: float | None = None  # monotonic time of the WebSocket drop
    version: str = "2.0.1"  # the OCPP version of its (last) connection
    allowed_units: frozenset[str] | None = None  # 1.6: ChargingScheduleAllowedChargingRateUnit as read (W, A)
    default: tuple[float, float] | None = None  # the TxDefaultProfile it accepted: (kW, station time from)

    @property
    def id(self) -> str:
        return self.entry.id

    @property
    def rate_unit(self) -> str:
        """The unit of its profiles: the config's, else W (2.0.1; a 1.6 station that takes it), else A."""
        if self.entry.rate_unit is not None:
            return self.entry.rate_unit
        if self.version == "2.0.1" or (self.allowed_units is not None and "W" in self.allowed_units):
            return "W"
        return "A"  # a 1.6 station that takes only Current, or that cannot say: A is what every AC one takes

    def evse(self, evse_id: object) -> Evse:
        if isinstance(evse_id, bool) or not isinstance(evse_id, int) or not 1 <= evse_id <= 64:
            raise RefusedError("PropertyConstraintViolation", "bad_evse", f"evseId {evse_id!r}: not an EVSE (1–64)")
        e = self.evses.get(evse_id)
        if e is None:
            e = self.evses[evse_id] = Evse(self, evse_id)
        return e


class Site:
    """Every station and EV of one gateway; OCPP handlers call in, the bus side reads batches out."""

    def __init__(self, config: GatewayConfig) -> None:
        self.config = config
        self.zone = ZoneInfo(config.timezone)
        self.stations: dict[str, Station] = {}
        self.evs: dict[str, EV] = {}
        self._order: list[str] = []  # EV ids, sorted: the batch order (the aggregator's slots, "ties by id")
        self.assumed: dict[str, int] = {}  # value → EVs that stay got it from the config, not the EV
        self._tx: int | None = None  # OCPP 1.6: the last transaction id the gateway gave
        self.flagged: dict[str, int] = {}  # closed loop: how often each flag was set
        self.on_flag: Callable[[Evse, str, bool], None] | None = None  # (EVSE, flag, set) as it changes

    def next_transaction_id(self) -> int:
        """OCPP 1.6: a new transaction id (the central system numbers them; an integer, 31 bits)."""
        # The first one from the clock: unlikely to meet one a station still runs from before a gateway restart.
        self._tx = int(time.time() * 1000) % 1_000_000_000 if self._tx is None else (self._tx + 1) % 2_000_000_000
        return self._tx

    # -- stations ---------------------------------------------------------------------------------

    def station(self, station_id: str) -> Station | None:
        st = self.stations.get(station_id)
        if st is None:
            entry = self.config.station_entry(station_id)
            if entry is None:
                return None
            st = self.stations[station_id] = Station(entry)
        return st

    def fail_safe_kw(self, st: Station) -> float:
        """The TxDefaultProfile's limit: the station's own, the gateway's, or its full power."""
        for v in (st.entry.fail_safe_kw, self.config.fail_safe_kw):
            if v is not None:
                return v
        return st.entry.max_power_kw

    # -- OCPP in ----------------------------------------------------------------------------------

    def status_notification(self, st: Station, timestamp: object, connector_status: object, evse_id: object,
                            connector_id: object = None, **_: object) -> None:
        e = st.evse(evse_id)
        t = parse_time(timestamp)
        if t < e.last_time:
            raise RefusedError("PropertyConstraintViolation", "out_of_order", f"StatusNotification at {timestamp} is "
                          f"older than the EVSE's last message")
        e.last_time = t
        if connector_status in OUT_OF_SERVICE and e.tx_id is not None:
            e.out_of_service = True  # the EV stays plugged; it cannot be charged now
        else:
            e.occupied, e.out_of_service = connector_status == "Occupied", False
        if e.ev_id is not None:
            self.refresh(e, t)

    def transaction_event(self, st: Station, event_type: object, timestamp: object, trigger_reason: object,
                          seq_no: object, transaction_info: object, meter_value: object = None,
                          evse: object = None, id_token: object = None, custom_data: object = None,
                          **_: object) -> None:
        t = parse_time(timestamp)
        if not isinstance(transaction_info, dict) or not isinstance(transaction_info.get("transaction_id"), str):
            raise RefusedError("OccurenceConstraintViolation", "bad_transaction",
                               "transactionInfo.transactionId missing")
        tx = transaction_info["transaction_id"]
        if isinstance(seq_no, bool) or not isinstance(seq_no, int) or seq_no < 0:
            raise RefusedError("TypeConstraintViolation", "bad_value", f"seqNo {seq_no!r}")
        e = self._tx_evse(st, tx, evse, event_type)
        if e.tx_id == tx and seq_no <= e.seq_no:
            raise RefusedError("PropertyConstraintViolation", "out_of_sequence",
                          f"transaction {tx}: seqNo {seq_no} not above {e.seq_no} (a replay or out of order)")
        if t < e.last_time:
            raise RefusedError("PropertyConstraintViolation", "out_of_order",
                          f"transaction {tx}: {timestamp} is older than the EVSE's last message")
        samples = read_samples(meter_value, st.entry)
        ext = _extension(custom_data)
        token = id_token.get("id_token") if isinstance(id_token, dict) else None
        token = token if isinstance(token, str) else None
        if e.tx_id != tx:  # Started, or a transaction we first hear of (the gateway restarted): it begins here
            self.begin(e, tx, t, token, samples)
        elif e.driver_id is None:  # a token presented after plug-in (an Updated, triggerReason Authorized)
            e.driver_id = driver_key(token)
        e.seq_no, e.last_time = seq_no, t
        self.meter(e, samples, t)
        e.exact.update(ext)
        state = transaction_info.get("charging_state")
        if event_type == "Ended":
            ev = self.evs.get(e.ev_id) if e.ev_id is not None else None
            self.end(e, t)
            if ev is not None:
                ev.changed = True
            return
        if state is not None:
            e.occupied = state in PLUGGED_STATES
            e.loop.state(state)
        elif trigger_reason in ("CablePluggedIn", "EVDetected"):
            e.occupied = True
        elif trigger_reason == "EVDeparted":
            e.occupied = False
        self.refresh(e, t)

    def meter_values(self, st: Station, evse_id: object, meter_value: object, custom_data: object = None,
                     **_: object) -> None:
        if evse_id == 0:
            return  # the station's main meter: not an EV's
        e = st.evse(evse_id)
        times = [parse_time(mv.get("timestamp")) for mv in meter_value if isinstance(mv, dict)] \
            if isinstance(meter_value, list) else []
        t = max(times) if times else e.last_time
        if t < e.last_time:
            raise RefusedError("PropertyConstraintViolation", "out_of_order", "MeterValues older than the EVSE's last "
                          "message")
        e.last_time = t
        self.meter(e, read_samples(meter_value, st.entry), t)
        e.exact.update(_extension(custom_data))
        if e.ev_id is not None:
            self.refresh(e, t)

    def charging_needs(self, st: Station, charging_needs: object, evse_id: object, custom_data: object = None,
                       **_: object) -> None:
        e = st.evse(evse_id)
        if not isinstance(charging_needs, dict):
            raise RefusedError("FormatViolation", "bad_needs", "chargingNeeds missing")
        if "departure_time" in charging_needs:
            e.departure = parse_time(charging_needs["departure_time"])
        ac = charging_needs.get("ac_charging_parameters")
        dc = charging_needs.get("dc_charging_parameters")
        volts = st.entry.voltage_v * st.entry.phases
        if isinstance(ac, dict):
            e.need_kwh = _number(ac.get("energy_amount"), "energyAmount") / 1000.0
            if "ev_max_current" in ac:
                e.ev_max_kw = _number(ac["ev_max_current"], "evMaxCurrent") * volts / 1000.0
            if "ev_min_current" in ac:
                e.ev_min_kw = _number(ac["ev_min_current"], "evMinCurrent") * volts / 1000.0
        if isinstance(dc, dict):
            if "energy_amount" in dc:
                e.need_kwh = _number(dc["energy_amount"], "energyAmount") / 1000.0
            if "ev_max_power" in dc:
                e.ev_max_kw = _number(dc["ev_max_power"], "evMaxPower") / 1000.0
            if "ev_energy_capacity" in dc:
                e.capacity_kwh = _number(dc["ev_energy_capacity"], "evEnergyCapacity") / 1000.0
            if "state_of_charge" in dc and math.isnan(e.soc):
                e.soc = _number(dc["state_of_charge"], "stateOfCharge") / 100.0
        if e.need_kwh is not None and not 0 <= e.need_kwh <= MAX_EV_KWH:
            raise RefusedError("PropertyConstraintViolation", "bad_value", f"energyAmount {e.need_kwh * 1000:g} Wh")
        e.need_at_kwh = e.delivered()
        e.exact.update(_extension(custom_data))
        e.assumed -= {"departure", "energy"} if e.departure is not None else {"energy"}
        if e.ev_id is not None:
            self.refresh(e, e.last_time)

    def station_gone(self, st: Station) -> int:
        """The station's WebSocket has been gone past the grace: its EVs are reported unplugged."""
        n = 0
        for e in st.evses.values():
            if e.ev_id is not None:
                ev = self.evs.get(e.ev_id)
                self.end(e, e.last_time, keep_tx=True)
                if ev is not None:
                    ev.changed = True
                    n += 1
        return n

    # -- the state machine -------------------------------------------------------------------------

    def _tx_evse(self, st: Station, tx: str, evse: object, event_type: object) -> Evse:
        for e in st.evses.values():
            if e.tx_id == tx:
                return e
        evse_id = evse.get("id") if isinstance(evse, dict) else None
        if evse_id is None:
            raise RefusedError("OccurenceConstraintViolation", "bad_transaction",
                          f"transaction {tx} is unknown and names no evse")
        e = st.evse(evse_id)
        if e.tx_id is not None and e.tx_id != tx and event_type != "Started":
            raise RefusedError("PropertyConstraintViolation", "out_of_sequence",
                          f"EVSE {evse_id} runs transaction {e.tx_id}, not {tx}")
        return e

    def _ev_id(self, st: Station, e: Evse, token: str | None) -> tuple[str, IdTokenEntry | None]:
        # Id tokens are case-insensitive (OCPP's CiString): one card read in either case by two stations is one EV.
        key = token_key(token) if isinstance(token, str) else None
        entry = self.config.id_tokens.get(key) if key is not None else None
        if entry is not None and entry.ev_id is not None:
            return entry.ev_id, entry
        if self.config.ev_id == "id_token" and key is not None and valid_id(key):
            return key, entry
        return f"{st.id}-{e.evse_id}", entry

    def begin(self, e: Evse, tx: str, t: float, id_token: str | None, samples: dict[str, float]) -> None:
        """A transaction begins on `e` at `t` (Started; or one the gateway first hears of, after its restart)."""
        if e.tx_id is not None:  # a new transaction replaces one whose end we never heard of
            self.end(e, t)
        st = e.station
        ev_id, token = self._ev_id(st, e, id_token)
        other = self.evs.get(ev_id)
        if other is not None and other.evse is not None and other.evse is not e:
            self.end(other.evse, t)  # the EV left the other EVSE without it telling us
        e.tx_id, e.ev_id, e.seq_no, e.started_at = tx, ev_id, -1, t
        e.register0_kwh = samples.get("register_kwh", e.register_kwh)
        e.departure = e.need_kwh = e.need_at_kwh = e.capacity_kwh = e.ev_max_kw = e.ev_min_kw = None
        e.exact, e.sent, e.assumed, e.counted, e.soc = {}, None, set(), set(), NAN
        e.occupied, e.token, e.out_of_service = True, token, False
        e.driver_id = driver_key(id_token)
        e.loop.begin(t)
        if other is None:
            other = self.evs[ev_id] = EV(ev_id, st.id)
            self._order = sorted(self.evs)
        other.evse = e
        other.station_id = st.id

    def end(self, e: Evse, t: float, keep_tx: bool = False) -> None:
        """The stay on `e` is over (`keep_tx`: only for the bus, the station being gone; its transaction may go on)."""
        ev = self.evs.get(e.ev_id) if e.ev_id is not None else None
        if ev is not None and ev.evse is e:
            ev.needed = self._lacked(e)
            ev.power = e.power_kw  # the last interval's mean, reported once more with the departure
            ev.plugged = False
            ev.departure = ev.to_full = ev.soc = NAN
            ev.not_following = ev.not_drawing = False
            ev.driver_id = None
            ev.evse = None
            ev.changed = True
        if not keep_tx:
            e.tx_id = e.ev_id = e.driver_id = None
            e.sent = None
            e.occupied = e.out_of_service = False
            e.exact = {}
            e.loop.begin(t)

    def meter(self, e: Evse, samples: dict[str, float], t: float) -> None:
        """Meter values of `e` at `t` (what `reduce_samples` read); a power is a reading for the closed loop."""
        if "register_kwh" in samples:
            e.register_kwh = samples["register_kwh"]
            if e.register0_kwh is None:
                e.register0_kwh = e.register_kwh
        if "power_kw" in samples:  # without a power sample the last one stands
            e.power_kw = samples["power_kw"]
            e.loop.reading(t, e.power_kw)
        if "soc" in samples:
            e.soc = samples["soc"]

    def _defaults(self, e: Evse) -> list[Assumptions]:
        return [a for a in (e.token, e.station.entry, self.config.defaults) if a is not None]

    def _lacked(self, e: Evse) -> float:
        if "need" in e.exact:
            return float(e.exact["need"])
        return self._need(e)

    def _need(self, e: Evse) -> float:
        if e.need_kwh is not None:
            return max(0.0, e.need_kwh - (e.delivered() - (e.need_at_kwh or 0.0)))
        for a in self._defaults(e):
            if a.energy_kwh is not None:
                e.assumed.add("energy")
                return max(0.0, a.energy_kwh - e.delivered())
        e.assumed.add("energy")
        return 0.0

    def _departure(self, e: Evse) -> float:
        if e.departure is not None:
            return e.departure
        for a in self._defaults(e):
            if a.stay_h is not None:
                e.assumed.add("departure")
                return e.started_at + a.stay_h * 3600.0
            if a.departure is not None:
                e.assumed.add("departure")
                h, m = (int(x) for x in a.departure.split(":"))
                local = datetime.fromtimestamp(e.started_at, self.zone)
                dep = local.replace(hour=h, minute=m, second=0, microsecond=0)
                if dep.timestamp() <= e.started_at:
                    dep = (local + timedelta(days=1)).replace(hour=h, minute=m, second=0, microsecond=0)
                return dep.timestamp()
        return NAN  # not declared: the aggregator's default stay

    def refresh(self, e: Evse, t: float) -> None:
        """The EV's row from its EVSE's state at `t` (a plugged EV), the closed loop judged."""
        ev = self.evs.get(e.ev_id) if e.ev_id is not None else None
        if ev is None:
            return
        if ev.evse is None and e.tx_id is not None:  # a station back within its transaction: it resumes
            ev.evse, ev.station_id = e, e.station.id
        if ev.evse is not e:
            return
        entry = e.station.entry
        x = e.exact
        high = float(x["max"]) if "max" in x else min(entry.max_power_kw, e.ev_max_kw or math.inf)
        low = float(x["min"]) if "min" in x else max(entry.min_power_kw, e.ev_min_kw or 0.0)
        if entry.station_limit_kw is not None:
            high = min(high, entry.station_limit_kw)  # one connector never gets more than its station
        to_full = NAN
        if "to_full" in x:
            to_full = float(x["to_full"])
        else:
            cap = e.capacity_kwh
            if cap is None:
                cap = next((a.battery_kwh for a in self._defaults(e) if a.battery_kwh is not None), None)
            if cap is not None and not math.isnan(e.soc):
                to_full = cap * (1.0 - e.soc)
        if "need" in x:
            needed = float(x["need"])
            e.assumed.discard("energy")  # the extension said it (after a start that had only the defaults)
        else:
            needed = self._need(e)
        if not math.isnan(to_full):
            needed = min(needed, to_full)  # the contract: a need that fits (which one is wrong cannot be told)
        ev.plugged = e.occupied
        ev.departure = self._departure(e) if e.occupied else NAN
        ev.needed = needed
        ev.to_full = to_full if e.occupied else NAN
        ev.power = e.power_kw
        ev.max_kw = high
        ev.min_kw = min(low, high)
        ev.modulating = bool(x["modulating"]) if "modulating" in x else entry.modulating
        ev.soc = e.soc if e.occupied else NAN
        ev.driver_id = e.driver_id if e.occupied else None
        if e.out_of_service:
            ev.max_kw = ev.min_kw = 0.0  # out of V until the connector is back
        loop = e.loop
        if loop.judge(self.config.closed_loop, t, e.station.default, high, low, needed) and e.occupied:
            for kind, now, was in (("not_following", loop.not_following, ev.not_following),
                                   ("not_drawing", loop.not_drawing, ev.not_drawing)):
                if now != was:
                    if now:
                        self.flagged[kind] = self.flagged.get(kind, 0) + 1
                    if self.on_flag is not None:
                        self.on_flag(e, kind, now)
        ev.not_following = e.occupied and loop.not_following
        ev.not_drawing = e.occupied and loop.not_drawing
        ev.changed = True

    # -- bus out ----------------------------------------------------------------------------------

    def columns(self, seq: int, time_s: float, gateway_id: str, only_changed: bool = False) -> dict | None:
        """Every EV (or those changed since the last batch) as one `EVStatusColumns` field map; None if none."""
        ids = [i for i in self._order if self.evs[i].changed] if only_changed else list(self._order)
        if not ids:
            return None
        rows = [self.evs[i] for i in ids]
        for r in rows:  # what the bus is told that came from the configuration, once per stay
            e = r.evse
            if e is not None and r.plugged and e.assumed - e.counted:
                for what in e.assumed - e.counted:
                    self.assumed[what] = self.assumed.get(what, 0) + 1
                e.counted |= e.assumed
        f = np.array([[r.departure, r.needed, r.to_full, r.power, r.max_kw, r.min_kw, r.soc] for r in rows],
                     dtype=np.float64).reshape(len(rows), 7)
        loop = {}
        if any(r.not_following or r.not_drawing for r in rows):  # only when the closed loop has something to say
            loop = {"not_following": u8_bytes(np.array([r.not_following for r in rows])),
                    "not_drawing": u8_bytes(np.array([r.not_drawing for r in rows]))}
        drivers = [r.driver_id for r in rows]
        if any(d is not None for d in drivers):  # only when a station has told one
            loop["driver_id"] = drivers
        return loop | {
            "v": 1, "seq": seq, "time": time_s, "gateway_id": gateway_id, "ev_id": ids,
            "station_id": [r.station_id for r in rows], "plugged": u8_bytes(np.array([r.plugged for r in rows])),
            "departure": f64_bytes(f[:, 0]), "energy_needed_kwh": f64_bytes(f[:, 1]),
            "energy_to_full_kwh": f64_bytes(f[:, 2]), "power_kw": f64_bytes(f[:, 3]),
            "max_power_kw": f64_bytes(f[:, 4]), "min_power_kw": f64_bytes(f[:, 5]),
            "modulating": u8_bytes(np.array([r.modulating for r in rows])), "soc": f64_bytes(f[:, 6]),
        }

    def published(self) -> None:
        """After a batch: an unplugged EV's last interval has been told, it draws nothing from now on."""
        for ev in self.evs.values():
            ev.changed = False
            if not ev.plugged and ev.power:
                ev.power = 0.0
                ev.changed = True

    # -- bus in: commands → TxProfiles ----------------------------------------------------------------

    def profile_for(self, ev_id: str, power_kw: float, valid_until: float) -> tuple[Evse, dict] | None:
        """The SetChargingProfile (snake_case, for `ocpp`'s call) a command needs, or None: nothing to send.

        Sent when the limit changes, or when the command runs longer than the profile the station holds
        (so an unchanged limit is re-sent once per control step, before the last one lapses); a repeat
        of what the station holds is not sent. An EV without an ongoing transaction gets nothing (a
        TxProfile needs one, K01.FR.03); the caller counts it.
        """
        e = self.to_send(ev_id, power_kw, valid_until)
        return None if e is None else (e, tx_payload(e, power_kw, valid_until))

    def to_send(self, ev_id: str, power_kw: float, valid_until: float) -> Evse | None:
        """The EVSE a command's TxProfile goes to, or None: the station holds it already (either version)."""
        ev = self.evs.get(ev_id)
        e = ev.evse if ev is not None else None
        if e is None or e.tx_id is None or not e.station.connected:
            raise LookupError(ev_id)
        if e.sent is not None and e.sent[0] == power_kw and e.sent[1] >= valid_until:
            return None
        return e

    def accepted(self, e: Evse, power_kw: float, valid_until: float, at: float | None) -> None:
        """The station accepted the TxProfile: it holds from the EVSE's last message on (or the wall clock
        `at` live, whichever is later), for the closed loop."""
        e.sent = (power_kw, valid_until)
        e.loop.accepted(kw_of(e.station.entry, limit_of(e.station.entry, power_kw, e.station.rate_unit),
                              e.station.rate_unit), valid_until, max(e.last_time, at if at is not None else -math.inf))

    def refused_profile(self, e: Evse) -> None:
        """The station refused every try of a TxProfile for its transaction (no smart charging, or a rule it
        keeps): it cannot be told anything, so it is not_following from its next status on (follow.py)."""
        e.loop.refused = True
        self.refresh(e, e.last_time)

    def default_accepted(self, st: Station, at: float | None) -> None:
        """The station accepted the TxDefaultProfile of boot (its limit is what a connector holds without us)."""
        last = max((e.last_time for e in st.evses.values()), default=-math.inf)
        kw = kw_of(st.entry, limit_of(st.entry, self.fail_safe_kw(st), st.rate_unit), st.rate_unit)
        st.default = (kw, max(last, at if at is not None else -math.inf))

    def default_profile(self, st: Station) -> dict:
        """The TxDefaultProfile of boot: the fail-safe, for every EVSE and every transaction to come."""
        return {"evse_id": 0, "charging_profile": {
            "id": TX_DEFAULT_ID, "stack_level": 0, "charging_profile_purpose": "TxDefaultProfile",
            "charging_profile_kind": "Relative",
            "charging_schedule": [schedule(st.entry, self.fail_safe_kw(st), 1, st.rate_unit)]}}


def tx_payload(e: Evse, power_kw: float, valid_until: float) -> dict:
    """OCPP 2.0.1 SetChargingProfile (snake_case) for the EVSE's transaction: the TxProfile, one id per EVSE."""
    return {"evse_id": e.evse_id, "charging_profile": {
        "id": TX_PROFILE_BASE + e.evse_id, "stack_level": 0, "charging_profile_purpose": "TxProfile",
        "charging_profile_kind": "Relative", "transaction_id": e.tx_id, "valid_to": format_time(valid_until),
        "charging_schedule": [schedule(e.station.entry, power_kw, e.evse_id, e.station.rate_unit)]}}


def limit_of(entry: OcppStation, power_kw: float, unit: str | None = None) -> float:
    """A kW limit in `unit` (default the entry's, else W), at most one decimal (W; or A per phase:
    kW / (V × phases))."""
    if (unit or entry.rate_unit or "W") == "W":
        return round(power_kw * 1000.0, 1)
    return round(power_kw * 1000.0 / (entry.voltage_v * entry.phases), 1)


def kw_of(entry: OcppStation, limit: float, unit: str | None = None) -> float:
    """The kW of a limit in the station's unit (or `unit`): `limit_of` undone."""
    if (unit or entry.rate_unit or "W") == "W":
        return limit / 1000.0
    return limit * entry.voltage_v * entry.phases / 1000.0


def period(entry: OcppStation, power_kw: float, unit: str) -> dict:
    """The one schedule period of a profile (both versions): from 0, the limit, and A's phases."""
    out: dict = {"start_period": 0, "limit": limit_of(entry, power_kw, unit)}
    if unit == "A":
        out["number_phases"] = entry.phases
    return out


def schedule(entry: OcppStation, power_kw: float, schedule_id: int, unit: str | None = None) -> dict:
    """An OCPP 2.0.1 chargingSchedule of one period."""
    unit = unit or entry.rate_unit or "W"
    return {"id": schedule_id, "charging_rate_unit": unit, "charging_schedule_period": [period(entry, power_kw, unit)]}
