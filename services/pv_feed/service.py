"""pv_feed: publishes PV every simulation step, from the core PV model or a CSV of (timestamp, kW).

In sim mode it answers the simulator's tick k with the sample of step k, stamped with the step's
start (`PVSample.time`) and its length; the aggregator uses it once the step has ended, as the
in-process simulator does. The sample also carries the day-ahead weather class of its day (I2)
and, where the source knows it, the day's true class.
"""

from __future__ import annotations

import csv
import queue
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from common.model.config import Config, ConfigError
from common.wire.bus import BusConfig, BusTimeoutError, Inbox, Keys, LivelinessWatch, open_session, publisher, subscribe
from common.wire.messages import PVSample, Tick
from services.clock import SimClock

SERVICE = "pv_feed"


class CsvPV:
    """A PV series from a CSV with a timestamp column (ISO 8601 or epoch s) and a kW column.

    The sample of a step is the mean of the rows inside it, or the last row before it when none
    (a zero-order hold: a coarser series is held over the finer steps).
    """

    def __init__(self, path: Path) -> None:
        try:
            with path.open(newline="", encoding="utf-8") as f:
                rows = list(csv.reader(f))
        except OSError as exc:
            raise ConfigError(f"cannot read PV CSV {path}: {exc.strerror or exc}") from None
        if rows and not _is_number(rows[0][-1]):
            rows = rows[1:]  # a header
        times, kws = [], []
        for n, row in enumerate(rows, start=1):
            if len(row) < 2:
                raise ConfigError(f"{path}: row {n}: expected 'timestamp,kW'")
            try:
                times.append(float(row[0]) if _is_number(row[0]) else datetime.fromisoformat(row[0]).timestamp())
                kws.append(max(0.0, float(row[1])))
            except ValueError as exc:
                raise ConfigError(f"{path}: row {n}: {exc}") from None
        if not times:
            raise ConfigError(f"{path}: no PV rows")
        order = np.argsort(times, kind="stable")
        self.t = np.asarray(times)[order]
        self.kw = np.asarray(kws)[order]

    def mean_kw(self, start_s: float, length_s: float) -> float:
        lo, hi = np.searchsorted(self.t, [start_s, start_s + length_s])
        if hi > lo:
            return float(self.kw[lo:hi].mean())
        return float(self.kw[lo - 1]) if lo > 0 else 0.0


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


@dataclass
class PVOptions:
    feed_id: str = "site"
    csv: Path | None = None
    start_timeout_s: float = 120.0
    step_timeout_s: float = 120.0


class PVFeed:
    """The sample of any step, from the model (`make_pv_source`) or the CSV."""

    def __init__(self, config: Config, opts: PVOptions) -> None:
        self.clock = SimClock(config)
        self.calendar = config.time.calendar()
        self.step_s = config.time.sim_step_min * 60.0
        self.feed_id = opts.feed_id
        self.csv = CsvPV(opts.csv) if opts.csv is not None else None
        self._config = config
        self._source = None
        self._day: tuple[int, object] | None = None
        self._seq = 0

    def warm_up(self) -> None:
        """Build the model and day 0 now, before joining the lockstep (the first step stays fast)."""
        if self.csv is None and self._day is None:
            from common.model.pv import make_pv_source

            self._source = make_pv_source(self._config)
            self._day = (0, self._source.day(0))

    def sample(self, step: int) -> PVSample:
        start = self.clock.step_epoch(step)
        self._seq += 1
        if self.csv is not None:
            return PVSample(seq=self._seq, time=start, feed_id=self.feed_id, interval_s=self.step_s,
                            power_kw=self.csv.mean_kw(start, self.step_s))
        d, i = self.calendar.day_step(step)  # the site's local day (23 or 25 h across a DST switch)
        if self._day is None or self._day[0] != d:
            if self._source is None:
                from common.model.pv import make_pv_source

                self._source = make_pv_source(self._config)
            self._day = (d, self._source.day(d))
        day = self._day[1]
        return PVSample(seq=self._seq, time=start, feed_id=self.feed_id, interval_s=self.step_s,
                        power_kw=float(self.calendar.fit_day(day.kw, d)[i]), weather_class=int(day.forecast_class),
                        observed_class=int(day.weather_class))


def run_pv_feed(config: Config, bus: BusConfig, opts: PVOptions) -> int:
    """Answer every tick with its step's PV sample until the closing tick; return samples sent."""
    feed = PVFeed(config, opts)
    feed.warm_up()
    keys = Keys(bus.site)
    inbox = Inbox(SERVICE, step_s=config.time.sim_step_min * 60.0, skew_s=config.clock_skew_s())
    sent = 0
    with open_session(bus) as session:
        sub = subscribe(session, keys.clock, inbox, Tick, "tick")
        # A steady stream: a declared publisher, declared before our token (common.wire.bus).
        pv_pub = publisher(session, keys.pv(opts.feed_id))
        sim = LivelinessWatch(session, keys.alive("charger_sim"), on_change=inbox.on_simulator)
        token = session.liveliness().declare_token(keys.alive(SERVICE))
        try:
            timeout = opts.start_timeout_s
            while True:
                try:
                    _, _, tick = inbox.get(timeout=timeout)
                except queue.Empty:
                    if sim.alive("charger_sim"):
                        continue  # a slow pace (--speed below 1), not a lost simulator
                    raise BusTimeoutError(f"pv_feed: no tick in {timeout:g} s") from None
                timeout = opts.step_timeout_s
                inbox.new_window(tick.time)  # the guard's flood caps count per step
                # The closing tick's sample too: a learning aggregator needs its forecast (the last s').
                pv_pub.put(feed.sample(tick.step))
                sent += 1
                if tick.end:
                    break
        finally:
            token.undeclare()
            sim.undeclare()
            pv_pub.undeclare()
            sub.undeclare()
    return sent
