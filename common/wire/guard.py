"""Admission of received messages: per-source order, a flood cap, rejection counts, bounded logging.

What arrives on the bus is not trusted. Before a message reaches a service's loop it passes, per
source (the key expression it came on, which for every key of docs/design.md §8 names one publisher):

1. **flood cap, raw**: at most `raw_limit` samples per source per window, counted *before* decoding,
   so a babbling publisher costs a dictionary lookup, not a msgpack parse;
2. **decode** (`common.wire.messages.decode`: schema, types, ranges);
3. **order**: `seq` must increase per source. A sample whose `seq` is not above the last accepted
   one is a duplicate (equal) or out of order (lower) — unless its `time` is later than the last
   accepted one, which is a publisher that restarted and counts from 0 again (accepted). A `time`
   more than `horizon_s` (the tolerated clock skew) ahead of both the loop's clock (`now`, set by
   the loop) and the source's last stamp is rejected as `future`. And a stamp ahead of the loop's
   clock (by more than `lead_s`, how far ahead a message is stamped in normal operation) is
   remembered, for the restart rule, as the clock's time when it came: one forged message with
   `seq` 2⁶³−1 and a `time` minutes ahead cannot make the good messages after it `out_of_order`;
4. **flood cap, valid**: at most `flood_limit` valid messages per source per window (a gateway stuck
   re-sending): the rest never reach the loop.

The loop opens a new window at each of its own steps (a lockstep tick, a live control step), so
the caps scale with the cadence instead of with wall time (a lockstep run at speed 0 is
legitimately fast). A legitimate source sends one message per step, or a few per control step.
What a cap cannot tell apart is a hostile publisher on a legitimate key: that is the router's
access control (docs/security.md).

Every rejection is counted by reason (`Rejections`, shared with the loop's own checks and copied
into telemetry) and logged at most once per reason per `log_interval_s`, with the count since the
last line: a flood cannot flood the log.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Callable

FLOOD_LIMIT = 1000  # valid messages per source per window: legit sources send one per step, a few per control step
RAW_LIMIT = 20 * FLOOD_LIMIT  # samples of any kind per source per window, before decoding
LOG_INTERVAL_S = 10.0
FUTURE_S = 2400.0  # tolerated clock skew by default: two control steps of 20 min (`site.clock_skew_s`)


class Rejections(dict):
    """reason → count; safe to add to from zenoh's threads and the loop alike.

    With a `log` every rejection is also logged (at its bounded rate) where it is counted — the
    inbox's own checks and the loop's (`key_mismatch`, `unknown_feed`, `unknown_ev`) alike, so no
    reason is counted in telemetry without a line. `Inbox` attaches its log to the counts it is given.
    """

    def __init__(self, log: RateLimitedLog | None = None) -> None:
        super().__init__()
        self._lock = threading.Lock()
        self.log = log

    def add(self, reason: str, n: int = 1, source: str = "", detail: str = "") -> None:
        """Count `n` rejections for `reason`; `source` (the key it came on) and `detail` go to the log."""
        with self._lock:
            self[reason] = self.get(reason, 0) + n
        if self.log is not None:
            self.log(reason, source or "?", detail, n)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self)


class RateLimitedLog:
    """One line per reason per interval, saying how many were rejected since the previous line."""

    def __init__(self, name: str, interval_s: float = LOG_INTERVAL_S,
                 write: Callable[[str], None] | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.name, self.interval_s, self.clock = name, interval_s, clock
        self.write = write or (lambda line: print(line, file=sys.stderr, flush=True))
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._pending: dict[str, int] = {}
        self.lines = 0

    def __call__(self, reason: str, source: str, detail: str, n: int = 1) -> None:
        now = self.clock()
        with self._lock:
            n += self._pending.get(reason, 0)
            last = self._last.get(reason)
            if last is not None and now - last < self.interval_s:
                self._pending[reason] = n
                return
            self._last[reason] = now
            self._pending[reason] = 0
            self.lines += 1
        self.write(f"{self.name}: rejected {n} message(s) ({reason}); latest on {source}: {detail[:200]}")


class SourceGuard:
    """The flood cap and the order check of every source, for one receiving service."""

    def __init__(self, flood_limit: int = FLOOD_LIMIT, raw_limit: int = RAW_LIMIT, horizon_s: float = FUTURE_S,
                 lead_s: float = 0.0) -> None:
        self.flood_limit, self.raw_limit, self.horizon_s = flood_limit, raw_limit, horizon_s
        self.lead_s = lead_s  # lockstep: a step's messages are stamped one step ahead of the last tick served
        self.now: float | None = None  # the loop's clock (epoch s; simulated in sim mode); None: not known yet
        self._lock = threading.Lock()
        self._raw: dict[str, int] = {}
        self._valid: dict[str, int] = {}
        self._last: dict[str, tuple[int, float, float]] = {}  # source → (seq, time, time as trusted)
        self.restarts = 0  # publishers seen counting from 0 again (accepted)

    def new_window(self) -> None:
        """The loop's step: every source may send its quota again."""
        self._raw, self._valid = {}, {}

    def count(self, source: str) -> bool:
        """Count one raw sample of `source`; False once it is over `raw_limit` this window."""
        w = self._raw
        n = w.get(source, 0) + 1
        w[source] = n
        return n <= self.raw_limit

    def count_valid(self, source: str) -> bool:
        """Count one valid, in-order message of `source`; False once it is over `flood_limit` this window."""
        w = self._valid
        n = w.get(source, 0) + 1
        w[source] = n
        return n <= self.flood_limit

    def order(self, source: str, seq: int, t: float) -> str | None:
        """None when (seq, time) is new for `source` (and remember it), else the rejection reason."""
        with self._lock:
            return self._order(source, seq, t)

    def _order(self, source: str, seq: int, t: float) -> str | None:
        last = self._last.get(source)
        now = self.now
        # Ahead of what we know of time — the loop's clock or this source's own last stamp, so a
        # consumer that lags behind its queue (a PV feed outside the lockstep) rejects nothing real.
        ref = max(now if now is not None else -math.inf, last[1] if last is not None else -math.inf)
        if ref > -math.inf and t > ref + self.horizon_s:  # nothing known yet: nothing to compare with
            return "future"
        if last is not None and seq <= last[0]:
            if seq == last[0] and t == last[1]:
                return "duplicate"
            if t <= last[2]:
                return "duplicate" if seq == last[0] else "out_of_order"
            self.restarts += 1
        # A stamp ahead of our clock is not trusted as the bar later messages must clear.
        trusted = t if now is None else min(t, now + self.lead_s)
        self._last[source] = (seq, t, trusted)
        return None

    def count_many(self, sources: list[str]) -> list[bool]:
        """`count` of each of `sources`, in order (a drain's per-EV samples: one call for thousands)."""
        w, limit, out = self._raw, self.raw_limit, []
        for source in sources:
            n = w.get(source, 0) + 1
            w[source] = n
            out.append(n <= limit)
        return out

    def admit_many(self, sources: list[str], seqs: list[int], times: list[float]) -> list[str | None]:
        """`order`, then `count_valid` where in order, of each message, in order: None where admitted, else the
        reason (`flood` past `flood_limit`). The plain case — a source seen before, a later seq, a stamp within the
        horizon — is `order`'s outcome inline (a drain holds thousands); anything else goes through `order`."""
        out: list[str | None] = []
        last, w, limit, order = self._last, self._valid, self.flood_limit, self._order
        with self._lock:
            now, horizon = self.now, self.horizon_s
            floor = -math.inf if now is None else now
            cap = math.inf if now is None else now + self.lead_s
            for source, seq, t in zip(sources, seqs, times, strict=True):
                p = last.get(source)
                if p is None or seq <= p[0] or t > (floor if floor > p[1] else p[1]) + horizon:
                    reason = order(source, seq, t)
                else:
                    last[source] = (seq, t, t if t <= cap else cap)  # = min(t, cap), as `_order` keeps it
                    reason = None
                if reason is None:
                    n = w.get(source, 0) + 1
                    w[source] = n
                    if n > limit:
                        reason = "flood"
                out.append(reason)
        return out

    def resync(self) -> None:
        """Forget the clock and every source's stamps: the next message of each is taken as new. For a lockstep
        service whose simulator came back after a lost router link: its clock moved on meanwhile, and a tick
        beyond the tolerated skew of the last one seen would otherwise be `future` for good."""
        with self._lock:
            self.now = None
            self._last.clear()

    def forget(self, source: str) -> None:
        with self._lock:
            self._last.pop(source, None)
