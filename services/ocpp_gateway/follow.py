"""The closed loop: does a connector draw what the limit it holds allows? (docs/ocpp.md, "The closed loop".)

Both OCPP versions feed it the same way: the profile a station accepted (`Loop.accepted`, and the station's
TxDefaultProfile for when none is in force), each metered power with its time stamp (`Loop.reading`), and
what the station says of the EV (`Loop.state`: SuspendedEV, Charging). `Loop.judge` then tells

- `not_following`: `rule.intervals` readings in a row beyond the limit in force by more than the tolerance,
  each over an interval wholly under that limit (a reading whose interval began before the profile was
  accepted, or straddles its validTo, is not judged). One reading within the limit clears it. A station
  that refuses the transaction's TxProfile (`refused`: one without smart charging) is not_following until
  it accepts one: whatever it draws is a load nobody can move.
- `not_drawing`: the station says SuspendedEV, or `rule.intervals` readings in a row at ≈ 0 under a limit
  the EV could charge at (above `idle_kw` and its minimum), while it still needs energy. Power drawn, or
  the station saying Charging, clears it; otherwise it is lifted after `rule.recheck_s` unless the station
  still says SuspendedEV (an EV that is not counted on is offered nothing, so the station then says
  SuspendedEVSE and neither its state nor its meter can tell when it would draw again: it is tried again).

Times are the station's (its messages' time stamps): the simulated clock in lockstep, the wall clock live.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.ocpp_gateway.config import ClosedLoop

NEEDS_KWH = 1e-3  # a need below this is none: a full EV that stops drawing is not "not drawing"


@dataclass
class Loop:
    """One connector's closed loop over its current transaction."""

    kw: float | None = None  # the TxProfile the station accepted (kW), or None
    until: float = math.inf  # … its validTo
    since: float = -math.inf  # … station time from which it holds
    last_t: float = -math.inf  # the last reading's time: the next reading's interval begins there
    pending: tuple[float, float] | None = None  # a reading (time, kW) not judged yet
    over: int = 0  # readings in a row beyond the limit
    idle: int = 0  # readings in a row at ≈ 0 under a positive limit while the EV needs energy
    suspended_ev: bool = False  # the station says the EV does not take what is offered
    dry_since: float | None = None  # station time it became not_drawing (by its state or its meter)
    refused: bool = False  # the station refused the transaction's TxProfile: whatever it draws, it draws
    not_following: bool = False
    not_drawing: bool = False

    def begin(self, t: float) -> None:
        """A transaction begins at `t`: nothing of the last one holds (its TxProfile ended with it)."""
        self.__dict__.update(Loop(last_t=t).__dict__)

    def accepted(self, kw: float, until: float, since: float) -> None:
        """A TxProfile accepted at station time `since`; the same limit re-sent with a later validTo (every
        control step) continues the one in force, so its readings stay judged."""
        if not (self.kw == kw and self.until >= since):
            self.since = since
        self.kw, self.until = kw, until
        if self.refused:  # it takes profiles after all: judged by its meter from here on
            self.refused, self.over, self.not_following = False, 0, False

    def reading(self, t: float, kw: float) -> None:
        if t > self.last_t:
            self.pending = (t, kw)

    def state(self, charging_state: str | None) -> None:
        """What the station says of the connector (OCPP 1.6 status, 2.0.1 chargingState)."""
        self.suspended_ev = charging_state == "SuspendedEV"
        if charging_state == "Charging":
            self.idle, self.dry_since = 0, None

    def limit_at(self, t: float, default: tuple[float, float] | None) -> tuple[float, float] | None:
        """(kW, since) in force at `t`: the TxProfile until its validTo, then the TxDefaultProfile (None: none)."""
        if self.kw is not None and t <= self.until:
            return self.kw, self.since
        if default is None:
            return None
        since = self.until if self.kw is not None else -math.inf
        return default[0], max(since, default[1])

    def judge(self, rule: ClosedLoop, t: float, default: tuple[float, float] | None, cap_kw: float,
              min_kw: float, need_kwh: float) -> bool:
        """Take the pending reading (if any) and say whether a flag changed. `default`: the station's
        TxDefaultProfile (kW, since), `cap_kw` the most the connector can deliver (its station's and the EV's
        maximum), `min_kw` the least the EV charges at, `need_kwh` what the stay still needs."""
        before = (self.not_following, self.not_drawing)
        if not rule.enabled:
            self.not_following = self.not_drawing = False
            return before != (False, False)
        needs = need_kwh > NEEDS_KWH
        r, self.pending = self.pending, None
        if r is not None:
            at, kw = r
            start, self.last_t = self.last_t, at
            held = self.limit_at(at, default)
            if held is not None and held[1] <= start:  # the interval wholly under one limit: judged
                limit = held[0]
                if kw > limit + max(rule.tolerance_kw, rule.tolerance * limit):
                    self.over += 1
                else:
                    self.over, self.not_following = 0, False
                if self.over >= rule.intervals:
                    self.not_following = True
                offered = min(limit, cap_kw)
                if kw > rule.idle_kw:
                    self.idle, self.dry_since = 0, None
                elif needs and offered > rule.idle_kw and offered >= min_kw - 1e-9:
                    self.idle += 1
                    if self.idle >= rule.intervals and self.dry_since is None:
                        self.dry_since = at
                else:
                    self.idle = 0
        if self.refused:
            self.not_following = True
        if self.suspended_ev and needs and self.dry_since is None:
            self.dry_since = t
        if self.dry_since is not None and t - self.dry_since >= rule.recheck_s and not self.suspended_ev:
            self.idle, self.dry_since = 0, None  # tried again from now
        self.not_drawing = needs and self.dry_since is not None
        return before != (self.not_following, self.not_drawing)
