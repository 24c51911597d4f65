"""Station presence from zenoh liveliness tokens (issue 6, item 2).

Every station or gateway declares `alive/station/<source_id>` (`Keys.station_alive`); zenoh drops
the token when its session ends, however it ends: a clean close, `kill -9` (the router sees the TCP
connection reset within milliseconds, measured), or a silent network loss (after the link lease,
10 s by default). The aggregator takes the EVs of a source whose token has been absent for longer
than `grace_s` as unavailable (`AggregatorCore.drop_sources`), until the source reports again.

Why a grace period: a router restart drops every token at once, and zenoh clients reconnect on
their own a few seconds later (measured with zenoh 1.10.2: the clients retry 1, 3, 7, 11, … s after
the loss — `connect/retry`, period_init_ms 1000 doubling up to period_max_ms 4000 — so they are back
at most ~4 s after the router listens again, and each session re-declares its tokens and
subscriptions by itself). A station's short reboot is the same.

Why also a hold-off, and which: when the router restarts, the aggregator's own link to it drops
too, so it cannot see any token, present or not. Absence is therefore counted only while the
aggregator has a router link (observed directly with a transport events listener, not guessed):
while the link is down nobody new is declared gone, and the time without a link is not counted
as absence afterwards. So a router restart longer than the grace still declares nobody gone, and
a station that died before the outage keeps its count. The token deletions that arrive a few
milliseconds before zenoh reports the link itself gone (the order is not fixed, measured) accrue
only those milliseconds. We deliberately do NOT treat "most sources dropped at once" as an outage
while our link is up: a site power cut, a station switch or a router between the stations and
ours (stations → R2 → R1 ← aggregator, R2 down) look exactly like that, and then the stations'
EVs really cannot be commanded — the grace alone covers such a router's restart. The hold-off
applies once a router link has been seen: a peer-mode aggregator without a router has no link to
lose, and relies on the grace alone.

Sources that never declared a token are not tracked (a gateway without presence support still
works: its EVs stay until it reports them unplugged). zenoh aggregates tokens by key: two sessions
holding the same key delete it only when the last one goes (measured), so a station restarted
before its old session closed is never seen gone.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import zenoh

from common.wire.bus import Keys, LivelinessWatch


class PresenceState:
    """The bookkeeping without zenoh: token and router-link events in, `gone(now)` out.

    Thread-safe: the events come from zenoh's threads, `gone` from the control loop. All times are
    on one monotonic clock.
    """

    def __init__(self, grace_s: float) -> None:
        if grace_s < 0:
            raise ValueError(f"presence grace must be >= 0 s, not {grace_s:g}")
        self.grace_s = grace_s
        self._lock = threading.Lock()
        self._present: set[str] = set()
        self._since: dict[str, float] = {}  # absent source → start of its counted absence (blind time excluded)
        self._routers: set[str] = set()
        self._seen_router = False
        self._down_at: float | None = None  # the router link is down since then (None: up, or never had one)
        self.outages = 0  # router links lost so far
        self.last_outage_s = 0.0  # how long the last finished outage lasted

    # -- events (zenoh threads) ---------------------------------------------------------------

    def token(self, source_id: str, alive: bool, at: float) -> None:
        with self._lock:
            if alive:
                self._present.add(source_id)
                self._since.pop(source_id, None)
            else:
                self._present.discard(source_id)
                self._since.setdefault(source_id, at)  # a repeated deletion keeps the first

    def router_link(self, router_id: str, up: bool, at: float) -> None:
        with self._lock:
            was_up = bool(self._routers)
            if up:
                self._routers.add(router_id)
                self._seen_router = True
            else:
                self._routers.discard(router_id)
            if was_up and not self._routers:
                self._down_at = at
                self.outages += 1
            elif not was_up and self._routers and self._down_at is not None:
                down = self._down_at
                self._down_at = None
                self.last_outage_s = at - down
                for source, t0 in self._since.items():  # the blind interval is not absence
                    self._since[source] = t0 + (at - max(t0, down))

    # -- queries (control loop) ---------------------------------------------------------------

    @property
    def link_up(self) -> bool:
        """False only while a router link, once seen, is down (presence is on hold)."""
        with self._lock:
            return self._down_at is None

    def link_status(self) -> tuple[bool, int, float]:
        """(link up, outages so far, length of the last finished one in s), read together."""
        with self._lock:
            return self._down_at is None, self.outages, self.last_outage_s

    def gone(self, now: float) -> set[str]:
        """Sources whose token has been absent (while we could see) for longer than `grace_s`.

        While the router link is down the answer is frozen as of the moment it dropped.
        """
        with self._lock:
            ref = now if self._down_at is None else min(now, self._down_at)
            return {s for s, t0 in self._since.items() if ref - t0 > self.grace_s}

    def absent(self, now: float) -> dict[str, float]:
        """Every absent source → its counted absence in seconds (gone or still within the grace)."""
        with self._lock:
            ref = now if self._down_at is None else min(now, self._down_at)
            return {s: max(0.0, ref - t0) for s, t0 in self._since.items()}

    @property
    def present(self) -> set[str]:
        with self._lock:
            return set(self._present)


class Presence(PresenceState):
    """`PresenceState` fed by a liveliness subscriber on `alive/station/*` and the session's router links.

    Declared on the aggregator's own session (so "our link" is the link the commands go out on);
    `close()` before the session closes.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, grace_s: float,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(grace_s)
        self._clock = clock
        # Links first, so that the token history below is read with the link state already known.
        self._links = session.info.declare_transport_events_listener(self._on_transport, history=True)
        try:
            self._watch = LivelinessWatch(session, keys.all_station_alive, clock=clock, on_change=self.token)
        except Exception:
            self._links.undeclare()
            raise

    def _on_transport(self, event: zenoh.TransportEvent) -> None:
        transport = event.transport
        if transport.whatami == zenoh.WhatAmI.ROUTER:  # peers and clients are not "our link"
            self.router_link(str(transport.zid), event.kind == zenoh.SampleKind.PUT, self._clock())

    def close(self) -> None:
        self._watch.undeclare()
        self._links.undeclare()
