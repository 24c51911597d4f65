"""What a simulated OCPP station holds and says, whichever version it speaks (`ocpp.py` 2.0.1, `ocpp16.py` 1.6J):
its profiles and the limit they give, its transaction and meter, how it misbehaves when told to, and the shape
of a step's calls (`Msg`, `Messages`)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

from common.model.driver_ids import driver_key
from common.model.sessions import SessionFleet

CAR_LIMIT_SOC = 0.8  # a not-drawing EV's car takes nothing from this SOC on (a charge limit set in the car)
SIM_VOLTAGE_V = 230.0  # the simulated stations' phase voltage (A limits → kW)
ID_TOKEN_MAX = {"2.0.1": 36, "1.6": 20}  # IdTokenType.idToken string[0..36]; 1.6 IdToken CiString20Type


class Owner(Protocol):
    """What a station reports to its fleet."""

    rejected_profiles: list[tuple[str, str]]
    profiles: int
    now: float


class StepFleet(Protocol):
    """What a version's messages read of the fleet (`ocpp.OcppFleet`)."""

    st: Any
    at: list

    def ext(self, rep: Any, i: int, full: bool = False) -> dict | None: ...

    def departure_s(self, rep: Any, i: int) -> float: ...

    def takes(self, i: int) -> bool: ...


class SimHolds:
    """What a simulated station holds and does, whichever OCPP version it speaks: its profiles, its transaction,
    its meter and how it behaves. The version's class adds the handlers that fill it."""

    def _hold_init(self, owner: Owner) -> None:
        self.owner = owner
        self.ev: int | None = None  # the index of the EV plugged in, if any
        self.tx: str | int | None = None
        self.tx_count = 0
        self.seq_no = 0
        self.register_kwh = 0.0
        self.default_kw: float | None = None  # the TxDefaultProfile's limit (None: no limit, full power)
        self.tx_profile: tuple[int, float, float] | None = None  # (id, kW, validTo epoch) of the transaction
        self.max_kw = math.inf  # 1.6: a ChargePointMaxProfile's limit
        self.a_only = self.deaf = False  # takes only A; ignores every limit
        self.state: str | None = None  # the last state it said (Charging, SuspendedEV, SuspendedEVSE)

    def limit(self, now: float) -> tuple[bool, float]:
        """(charge at all, kW limit) for the step starting at `now`: the TxProfile until validTo, else the default."""
        p = self.tx_profile
        if p is not None and p[2] > now:
            kw = min(p[1], self.max_kw)
        elif self.default_kw is None:
            kw = self.max_kw
        else:
            kw = min(self.default_kw, self.max_kw)
        return kw > 0, kw

    def offer_state(self, now: float, takes: bool) -> str:
        """What the connector is now: offering (Charging, or SuspendedEV when the car does not take it), or not."""
        go, _ = self.limit(now)
        if not (go or self.deaf):
            return "SuspendedEVSE"
        return "Charging" if takes else "SuspendedEV"


def schedule_kw(sched: dict) -> float:
    """The kW of a chargingSchedule's first period (snake_case; A per phase at the simulated 230 V)."""
    first = sched["charging_schedule_period"][0]
    limit = float(first["limit"])
    if sched["charging_rate_unit"] == "W":
        return limit / 1000.0
    return limit * SIM_VOLTAGE_V * first.get("number_phases", 3) / 1000.0


class Msg(NamedTuple):
    """One OCPP call of a station's step: `payload` (or a function making it when its turn comes: a 1.6
    transaction's id is known only once StartTransaction is answered), and what to do with the answer."""

    cp: SimHolds
    payload: object
    then: Callable[[object], None] | None = None


class Messages:
    """A version's messages for the steps of `OcppFleet.messages`."""

    def __init__(self, fleet: StepFleet) -> None:
        self.fleet = fleet

    def boot(self) -> object:
        raise NotImplementedError

    def arrival(self, cp: SimHolds, i: int, rep, ts: str, now: float) -> list[Msg]:
        raise NotImplementedError

    def update(self, cp: SimHolds, i: int, rep, ts: str, now: float) -> list[Msg]:
        raise NotImplementedError

    def departure(self, cp: SimHolds, i: int, rep, ts: str) -> list[Msg]:
        raise NotImplementedError


def soc_of(rep: Any, i: int) -> float | None:
    """EV `i`'s SoC, or None where the fleet cannot tell (NaN)."""
    v = float(rep.soc[i])
    return v if v == v else None


def id_token(st: Any, rep: Any, i: int, version: str) -> str | None:
    """The id token EV i's station sends when its stay starts: in a sessions replay the session's driver (the
    replay's user id; one longer than the protocol allows as its stable hash, `driver_key`), or none where the
    file names none; else the simulated car's own card, its EV id (which the gateway takes as the EV id)."""
    if not isinstance(st.fleet, SessionFleet):
        return st.ids[i]
    return driver_key(rep.driver_id[i], ID_TOKEN_MAX[version]) if rep.driver_id is not None else None
