"""The VEN's state, apart from HTTP and the bus: events in, opt decisions and schedules out (docs/openadr.md).

`VenCore.on_distribute(events, now_s)` takes an `oadrDistributeEvent`'s list (every event the VTN holds
for us, as OpenADR 2.0b sends them), decides per event, and returns the `oadrCreatedEvent` responses;
what changed in the curve goes to `publish(start_s, step_s, values_kw, price, flag)`, the effective
curve from the current step to the end of the change. Faults are counted by reason (`counts`) and
logged one line each.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from services.openadr_ven.signals import (
    OK,
    OUT_OF_SEQUENCE,
    Event,
    EventBook,
    EventError,
    OptRule,
    opt_decision,
    parse_event,
)

Publish = Callable[[float, float, list[float], "list[float | None] | None", "str | None"], None]


@dataclass
class Held:
    """An event as last received: its parsed form (None: refused), the raw dict (re-parsed on a clock shift)."""

    raw: Mapping
    event: Event | None
    opt_in: bool
    code: int
    reason: str


@dataclass
class VenCore:
    book: EventBook
    rule: OptRule
    publish: Publish
    log: Callable[[str], None]
    default_unit: str | None = "kW"
    counts: Counter = field(default_factory=Counter)
    held: dict[str, Held] = field(default_factory=dict)
    shift_s: float = 0.0  # the VTN's clock less ours, applied to event times (0 within the tolerance)
    flags: dict[str, str] = field(default_factory=dict)  # the feed's degraded conditions: carried on what we publish
    published_until_s: float = -math.inf  # the end of the last curve published (a flag is republished up to it)

    # -- events -----------------------------------------------------------------------------------------

    def on_distribute(self, events: list[Mapping], now_s: float) -> list[dict]:
        """The responses to one `oadrDistributeEvent` (each event its code and opt), the curve republished."""
        responses, spans, seen = [], [], set()
        for raw in events:
            out = self._one(raw, now_s, spans)
            if out is not None:
                seen.add(out["event_id"])
                if out.pop("respond"):
                    responses.append(out)
        # OpenADR 2.0b: a distribute lists every event in force; one we hold and it no longer lists is over.
        for event_id in [e for e in self.held if e not in seen]:
            held = self.held.pop(event_id)
            if held.event is not None and self.book.remove(event_id) is not None:
                self.counts["absent"] += 1
                self.log(f"event {event_id}: no longer in the VTN's list: withdrawn as cancelled")
                spans.append((held.event.start_s, held.event.end_s))
        self._republish(spans, now_s)
        return responses

    def _one(self, raw: Mapping, now_s: float, spans: list[tuple[float, float]]) -> dict | None:
        desc = raw.get("event_descriptor") if isinstance(raw, Mapping) else None
        event_id = str(desc.get("event_id")) if isinstance(desc, Mapping) and desc.get("event_id") else None
        mod = desc.get("modification_number", 0) if isinstance(desc, Mapping) else 0
        if event_id is None:
            self.counts["malformed_event"] += 1
            self.log("an event without an eventID: ignored")
            return None
        response = {"event_id": event_id, "modification_number": mod if isinstance(mod, int) else 0}
        prev = self.held.get(event_id)
        if prev is not None and isinstance(mod, int) and prev.event is not None:
            if mod == prev.event.modification and not (desc.get("event_status") == "cancelled"
                                                        and not prev.event.cancelled):
                return response | self._answer(prev, raw)  # the same event again: the same answer, nothing changes
            if mod < prev.event.modification:
                self.counts["out_of_sequence"] += 1
                self.log(f"event {event_id}: modification {mod} after {prev.event.modification}: ignored")
                return response | {"respond": _required(raw), "response_code": OUT_OF_SEQUENCE,
                                   "response_description": "OUT OF SEQUENCE", "opt_type": _opt(prev.opt_in)}
        try:
            event = parse_event(raw, self.shift_s, self.default_unit)
        except EventError as exc:
            self.counts[exc.reason] += 1
            self.log(f"event {event_id}: refused ({exc.reason}): {exc}")
            if prev is not None and prev.event is not None and self.book.remove(event_id) is not None:
                spans.append((prev.event.start_s, prev.event.end_s))  # a broken modification: the old one is gone too
            self.held[event_id] = Held(raw, None, False, exc.code, str(exc))
            return response | {"respond": _required(raw), "response_code": exc.code,
                               "response_description": exc.reason.upper(), "opt_type": "optOut"}
        if prev is not None and prev.event is not None:
            spans.append((prev.event.start_s, prev.event.end_s))
        if event.cancelled:
            self.book.remove(event_id)
            self.counts["cancelled"] += 1
            self.log(f"event {event_id}: cancelled by the VTN: its intervals from now on back to the base curve")
            held = Held(raw, event, prev.opt_in if prev is not None else False, OK, "cancelled")
            self.held[event_id] = held
            return response | {"respond": _required(raw), "response_code": OK, "response_description": "OK",
                               "opt_type": _opt(held.opt_in)}
        if event.end_s <= now_s:
            self.counts["past"] += 1
            self.log(f"{event.describe()}: over before it arrived (now {now_s:.0f}): ignored")
            self.book.remove(event_id)
            self.held[event_id] = Held(raw, event, False, OK, "past")
            return response | {"respond": False}  # OpenADR: a completed event is not answered
        opt_in, why = opt_decision(event, self.rule, self.book)
        if prev is not None:
            self.counts["modified"] += 1
        self.log(f"{event.describe()}: opt {'in' if opt_in else 'out'}: {why}")
        if event.unsupported:
            self.log(f"event {event_id}: signals not acted on: {', '.join(event.unsupported)}")
        if event.price is not None:
            p = event.price.values
            self.log(f"event {event_id}: price {p.min():.4g} … {p.max():.4g} per kWh over {p.size} intervals")
        if opt_in:
            others = self.book.overlaps(event)
            self.book.put(event)
            if others:
                self.counts["overlap"] += 1
                self.log(f"event {event_id} overlaps {', '.join(others)}: the higher priority wins where they meet "
                         "(1 highest, 0 none), at equal priority the latest received")
            spans.append((event.start_s, event.end_s))
        elif self.book.remove(event_id) is not None:
            pass  # opted out of a modification: the old form is withdrawn (its span is already in `spans`)
        self.counts["opt_in" if opt_in else "opt_out"] += 1
        self.held[event_id] = Held(raw, event, opt_in, OK, why)
        return response | {"respond": _required(raw), "response_code": OK, "response_description": "OK",
                           "opt_type": _opt(opt_in)}

    def _answer(self, held: Held, raw: Mapping) -> dict:
        return {"respond": _required(raw) and held.reason != "past", "response_code": held.code,
                "response_description": "OK" if held.code == OK else "ERROR", "opt_type": _opt(held.opt_in)}

    # -- the curve out ----------------------------------------------------------------------------------

    def _republish(self, spans: list[tuple[float, float]], now_s: float) -> None:
        if not spans:
            return
        k_now = self.book.step_of(now_s)
        k0 = max(k_now, min(self.book.step_of(a) for a, _ in spans))
        k1 = max(self.book.step_after(b) for _, b in spans)
        self.publish_steps(k0, k1, now_s, zero_unknown=True)

    def publish_steps(self, k0: int, k1: int, now_s: float, zero_unknown: bool) -> int:
        """Publish the effective curve over steps k0 … k1−1 (a schedule per known run); how many were sent.

        `zero_unknown`: steps neither base nor event covers buy 0 kW (an event withdrawn where there is no
        base); else they are left out (the aggregator's fallback applies there)."""
        if k1 <= k0:
            return 0
        kw, price = self.book.curve(k0, k1)
        if zero_unknown:
            kw = np.nan_to_num(kw, nan=0.0)
        known = ~np.isnan(kw)
        sent = 0
        flag = "; ".join(f"{k}: {v}" for k, v in sorted(self.flags.items())) or None
        for a, b in _runs(known):
            p = price[a:b]
            prices = None if np.isnan(p).all() else [None if np.isnan(x) else float(x) for x in p]
            start = self.book.epoch_s + (k0 + a) * self.book.step_s
            self.publish(start, self.book.step_s, kw[a:b].tolist(), prices, flag)
            self.published_until_s = max(self.published_until_s, start + (b - a) * self.book.step_s)
            sent += 1
        return sent

    def set_flag(self, what: str, text: str | None, now_s: float) -> None:
        """A degraded condition begins (text) or ends (None): the curve in force is republished carrying it."""
        if self.flags.get(what) == text:
            return
        self._put_flag(what, text)
        self._publish_in_force(now_s)

    def _put_flag(self, what: str, text: str | None) -> None:
        if text is None:
            self.flags.pop(what, None)
        else:
            self.flags[what] = text

    def _publish_in_force(self, now_s: float) -> None:
        k0 = self.book.step_of(now_s)
        k1 = self.book.step_after(self.published_until_s) if math.isfinite(self.published_until_s) else k0
        self.publish_steps(k0, k1, now_s, zero_unknown=False)

    def set_shift(self, shift_s: float, now_s: float, flag: str | None = None) -> None:
        """A new offset of the VTN's clock: every event held is read again on the site's clock, republished.

        `flag` is the `clock` condition that goes with the offset (None: none): set before anything is
        republished, so that no schedule carries one offset's curve with another offset's text."""
        if shift_s == self.shift_s:
            return
        flagged = self.flags.get("clock") != flag
        self._put_flag("clock", flag)
        old = [(h.event.start_s, h.event.end_s) for h in self.held.values() if h.event is not None]
        self.shift_s = shift_s
        raws = [h.raw for h in self.held.values()]
        self.held.clear()
        for e in list(self.book.events):
            self.book.remove(e)
        spans: list[tuple[float, float]] = list(old)
        for raw in raws:
            self._one(raw, now_s, spans)
        self._republish(spans, now_s)
        if flagged:
            self._publish_in_force(now_s)  # the new text on the steps no event covers too

    def forget(self, now_s: float) -> None:
        """Drop the events over for a day (history)."""
        for event_id in [e for e, h in self.held.items() if h.event is not None and h.event.end_s < now_s - 86_400]:
            self.held.pop(event_id)
            self.book.remove(event_id)


def _required(raw: Mapping) -> bool:
    return raw.get("response_required", "always") != "never"


def _opt(opt_in: bool) -> str:
    return "optIn" if opt_in else "optOut"


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[a, b) of each run of True."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))
