"""reference_feed: the purchased curve on `evfleet/<site>/reference`, and a queryable that answers with it.

`evfleet reference-feed --file curve.csv|.json` publishes the file's schedules (`ReferenceSchedule`)
as it starts and, for a daily profile, each local day's ahead of it; it reloads the file when it
changes (an intraday update: the new schedule replaces the curve where it covers it). Its queryable
on the same key answers with every schedule still in force, oldest first, so an aggregator that
starts or restarts late has the curve at once. The simulator's side publishes the simulated case's
curve through the same `ReferencePublisher` (`services.charger_sim`), so lockstep and a real site
take the same path. An operator's own system may publish on the key instead: any publisher of
valid `ReferenceSchedule` messages is a feed.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from common.model.config import Config
from common.wire.bus import BusConfig, Keys, open_session, publisher
from common.wire.messages import ReferenceSchedule, encode
from services.reference_feed.curve import CurveFeeder, load_curve

SERVICE = "reference_feed"


class ReferencePublisher:
    """Publishes schedules on the site's reference key and serves those still in force on its queryable."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.key = keys.reference
        self._pub = publisher(session, self.key)
        self._queryable = session.declare_queryable(self.key, self._on_query)
        self._lock = threading.Lock()
        self._held: list[tuple[float, bytes]] = []  # (end epoch s, payload), in the order published
        self._seq = 0
        self.published = 0

    def publish(self, start_s: float, step_s: float, values_kw: list[float] | np.ndarray, now_s: float,
                price: list[float | None] | None = None, flag: str | None = None) -> None:
        """One schedule, stamped `now_s`; schedules that ended before `now_s` are no longer served.

        `price` (per value, None where unknown) and `flag` (the feed's degraded condition) are optional
        (`ReferenceSchedule`; the OpenADR VEN sends them)."""
        self._seq += 1
        values = [float(v) for v in values_kw]
        payload = encode(ReferenceSchedule(seq=self._seq, time=now_s, start=start_s, step_s=step_s,
                                           values_kw=values, price=price, flag=flag))
        end = start_s + len(values) * step_s
        with self._lock:
            self._held = [(e, p) for e, p in self._held if e > now_s] + [(end, payload)]
        self._pub.put(payload)
        self.published += 1

    def _on_query(self, query: zenoh.Query) -> None:
        with self._lock:
            held = list(self._held)
        for _, payload in held:
            query.reply(self.key, payload)

    def undeclare(self) -> None:
        self._queryable.undeclare()
        self._pub.undeclare()


@dataclass
class FeedOptions:
    file: Path
    check_s: float = 60.0  # how often the file is checked for changes and the days ahead are extended
    days_ahead: int = 1
    stop: threading.Event | None = None


def run_reference_feed(config: Config, bus: BusConfig, opts: FeedOptions, now: Callable[[], float] = time.time,
                       on_publish: Callable[[int], None] | None = None) -> int:
    """Publish the file's curve until stopped (Ctrl-C, `opts.stop`); return the schedules published."""
    calendar = config.time.calendar()
    zone = calendar.zone
    stop = opts.stop or threading.Event()
    keys = Keys(bus.site)
    feeder = CurveFeeder(load_curve(opts.file, zone), calendar, opts.days_ahead)
    mtime = opts.file.stat().st_mtime_ns
    with open_session(bus) as session:
        pub = ReferencePublisher(session, keys)
        token = session.liveliness().declare_token(keys.alive(SERVICE))
        try:
            while True:
                for schedule in feeder.due(now()):
                    pub.publish(*schedule, now_s=now())
                if on_publish is not None:
                    on_publish(pub.published)
                if stop.wait(opts.check_s):
                    break
                try:
                    seen = opts.file.stat().st_mtime_ns
                except OSError:
                    seen = mtime  # being replaced: read it at the next check
                if seen != mtime:
                    mtime = seen  # one line per change, however long a broken file stays broken
                    try:
                        curve = load_curve(opts.file, zone)
                    except Exception as exc:  # a half-written or broken update: keep serving the last good curve
                        print(f"{SERVICE}: {exc}; keeping the curve in force", file=sys.stderr, flush=True)
                    else:
                        feeder = CurveFeeder(curve, calendar, opts.days_ahead)
                        print(f"{SERVICE}: {opts.file} changed: publishing it again", file=sys.stderr, flush=True)
        finally:
            token.undeclare()
            pub.undeclare()
    return pub.published
