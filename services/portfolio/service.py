"""portfolio: one purchased curve for many sites, split across them every control step (docs/design.md §8.2).

`evfleet portfolio --sites a,b,c --curve FILE` reads every listed site's telemetry (`evfleet/<site>/telemetry`):
its band for the control step in force (`band_min_kw`, `band_max_kw`: its `n_min` and `n_max` EVs at their max,
within its power limit) and the energy its plugged EVs still need (the state's `need_kwh`). Each time a site's
telemetry shows a new control step, the portfolio's kW of the next one is split (`common.control.portfolio`:
each site's fixed share leaning towards the energy it still needs, within its band; out of reach, every site's
least or most scaled to the curve) and each site's share is published as a `ReferenceSchedule` on that site's own
reference key, which its aggregator follows as it would any reference feed; beyond the next control step every
site holds its fixed share of the curve (published a local day ahead, as a reference feed does). The split is made
from the telemetry the sites have sent, so it is one control step behind what they see when they decide
(measured: benchmarks/bench_portfolio.py).
A malformed or forged telemetry message is rejected and counted (the inbox's guard); the service keeps running.
"""

from __future__ import annotations

import queue
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.control.portfolio import split_kw
from common.control.reference import ReferenceCurve
from common.model.config import Config
from common.wire.bus import BusConfig, Inbox, Keys, open_session, subscribe
from common.wire.messages import Telemetry
from services.reference_feed.curve import Curve, CurveFeeder
from services.reference_feed.service import ReferencePublisher

SERVICE = "portfolio"

Schedule = tuple[float, float, list[float]]  # start epoch s, step s, kW per step


@dataclass
class SiteView:
    """What the portfolio knows of one site: its latest telemetry's band and need."""

    least_kw: float = 0.0
    most_kw: float = 0.0
    need_kwh: float = 0.0
    seen: bool = False


class PortfolioCore:
    """The split without the bus: telemetry in, each site's schedules out."""

    def __init__(self, config: Config, sites: list[str], shares: np.ndarray, curve: Curve) -> None:
        self.sites = list(sites)
        self.shares = np.asarray(shares, dtype=np.float64) / float(np.sum(shares))
        self.calendar = config.time.calendar()
        self.control_s = config.time.control_step_min * 60.0
        self.curve = ReferenceCurve(self.calendar.epoch_s, config.time.sim_step_min * 60.0)
        self.feeder = CurveFeeder(curve, self.calendar)
        self.views = {s: SiteView() for s in self.sites}
        self.last_c: int | None = None  # the latest control step a site's telemetry showed
        self.splits = 0

    def control_index(self, time_s: float) -> int:
        return int((time_s - self.calendar.epoch_s) // self.control_s)

    def on_telemetry(self, site: str, msg: Telemetry) -> dict[str, list[Schedule]]:
        """Take one site's telemetry; the schedules to publish now, by site."""
        out: dict[str, list[Schedule]] = {s: [] for s in self.sites}
        for start, step, values in self.feeder.due(msg.time):  # the curve as it comes, a day ahead
            self.curve.put(start, step, values)
            for s, share in zip(self.sites, self.shares, strict=True):
                out[s].append((start, step, [share * v for v in values]))
        v = self.views[site]
        if msg.band_min_kw is not None and msg.band_max_kw is not None:
            v.least_kw, v.most_kw, v.seen = msg.band_min_kw, msg.band_max_kw, True
            v.need_kwh = float(msg.state.get("need_kwh", 0.0))
        c = self.control_index(msg.time)
        if self.last_c is None or c > self.last_c:
            self.last_c = c
            for s, kw in self.split(c + 1).items():
                out[s].append((self.calendar.epoch_s + (c + 1) * self.control_s, self.control_s, [kw]))
        return {s: v for s, v in out.items() if v}

    def split(self, c: int) -> dict[str, float]:
        """Control step c's kW by site, among the sites heard from (the others keep their fixed share)."""
        spc = round(self.control_s / self.curve.step_s)
        k0 = round(c * self.control_s / self.curve.step_s)
        kw = self.curve.steps(k0, spc)
        known = [s for s in self.sites if self.views[s].seen]
        if np.isnan(kw).any() or not known:
            return {}
        idx = [self.sites.index(s) for s in known]
        total = float(kw.mean()) * float(self.shares[idx].sum())  # the part of the curve these sites carry
        views = [self.views[s] for s in known]
        share = split_kw(total, np.array([v.least_kw for v in views]), np.array([v.most_kw for v in views]),
                         np.array([v.need_kwh for v in views]), self.shares[idx])
        self.splits += 1
        return dict(zip(known, share.tolist(), strict=True))


@dataclass
class PortfolioOptions:
    sites: list[str]
    curve: Curve
    shares: list[float] | None = None  # relative; None: equal
    stop: threading.Event = field(default_factory=threading.Event)


def run_portfolio(config: Config, bus: BusConfig, opts: PortfolioOptions,
                  on_publish: Callable[[str, Schedule], None] | None = None) -> int:
    """Split the curve until stopped (Ctrl-C, `opts.stop`); return the control steps split."""
    shares = np.asarray(opts.shares if opts.shares is not None else [1.0] * len(opts.sites), dtype=np.float64)
    core = PortfolioCore(config, opts.sites, shares, opts.curve)
    inbox = Inbox(SERVICE, skew_s=config.clock_skew_s())
    by_key = {Keys(s).telemetry: s for s in opts.sites}
    with open_session(bus) as session:
        subs = [subscribe(session, key, inbox, Telemetry, "telemetry") for key in by_key]
        pubs = {s: ReferencePublisher(session, Keys(s)) for s in opts.sites}
        token = session.liveliness().declare_token(Keys(bus.site).alive(SERVICE))
        try:
            while not opts.stop.is_set():
                try:
                    _, key, msg = inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                assert isinstance(msg, Telemetry)
                for site, schedules in core.on_telemetry(by_key[key], msg).items():
                    for schedule in schedules:
                        pubs[site].publish(*schedule, now_s=msg.time)
                        if on_publish is not None:
                            on_publish(site, schedule)
        finally:
            token.undeclare()
            for s in subs:
                s.undeclare()
            for p in pubs.values():
                p.undeclare()
    print(f"{SERVICE}: {core.splits} control steps split over {len(opts.sites)} sites, "
          f"rejected {inbox.rejected.snapshot()}", file=sys.stderr, flush=True)
    return core.splits
