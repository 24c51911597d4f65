"""`evfleet monitor`: what a monitor sees of a site — one line per telemetry in a terminal, or a live web page.

Both read the bus through `MonitorFeed`: telemetry always; EV statuses, commands, the lockstep clock
and presence when asked (`Watch`). Every sample passes the same admission as the services' own
(`common.wire.bus.Inbox`: flood cap, decode, per-source order), because a monitor trusts the bus no
more than they do; what it refuses is counted by reason. A monitor never publishes: it declares
subscribers and liveliness subscribers only, so the `monitor` role of `secure-profile` (which may
subscribe to the whole site and receives telemetry) is all it needs.
"""

from __future__ import annotations

import contextlib
import queue
import re
import statistics
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from zoneinfo import ZoneInfo

import zenoh
from rich.console import Console

from common.wire.bus import (
    SITE_PATTERN,
    BusConfig,
    BusTimeoutError,
    Inbox,
    Keys,
    LivelinessWatch,
    open_session,
    sliced_get,
)
from common.wire.columns import ChargeCommandColumns, EVStatusColumns
from common.wire.guard import Rejections
from common.wire.messages import ChargeCommand, ChargeCommandBatch, EVStatus, EVStatusBatch, Message, Telemetry, Tick

# A monitor's flood window: a step (one telemetry) or a wall second, whichever comes first. Live
# stations may publish every second while telemetry comes every control step (20 min), far too long
# a window for the caps; lockstep at speed 0 runs many steps a second, each its own window.
WINDOW_S = 1.0
ALL_SITES = "*"  # `--site '*'`: every site's telemetry, and the portfolio's total
MAX_SITES = 1000  # `--site '*'`: sites followed at most; telemetry of one more is refused (`site_limit`)


def site_of(key: str) -> str:
    """The site of a key `evfleet/<site>/…`."""
    return key.split("/", 2)[1]


class SiteRejections(Rejections):
    """A monitor's rejections by reason, and by site as well (the site of the key each came on; `--site '*'`).

    A key of no site name, or of a site beyond the first `max_sites` counted, is counted by reason only."""

    def __init__(self, max_sites: int = MAX_SITES) -> None:
        super().__init__()
        self.max_sites = max_sites
        self.by_site: dict[str, dict[str, int]] = {}

    def add(self, reason: str, n: int = 1, source: str = "", detail: str = "") -> None:
        site = source.split("/", 2)[1] if source.count("/") >= 2 else ""
        if re.fullmatch(SITE_PATTERN, site):
            with self._lock:
                counts = self.by_site.get(site)
                if counts is None and len(self.by_site) < self.max_sites:
                    counts = self.by_site[site] = {}
                if counts is not None:
                    counts[reason] = counts.get(reason, 0) + n
        super().add(reason, n, source, detail)

    def snapshot_by_site(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {site: dict(counts) for site, counts in self.by_site.items()}


@dataclass(frozen=True)
class Watch:
    """What a monitor subscribes to besides telemetry."""

    statuses: bool = False  # per-EV statuses and gateway batches
    commands: bool = False  # per-EV commands and gateway batches
    clock: bool = False  # the lockstep's ticks and acks (sim mode): decision latency, fail-safe steps
    presence: bool = False  # liveliness tokens of the services and the stations

    @classmethod
    def everything(cls) -> Watch:
        return cls(statuses=True, commands=True, clock=True, presence=True)


@dataclass(frozen=True)
class BusEvent:
    """One admitted message (or a presence change), stamped with its wall-clock arrival in zenoh's thread."""

    tag: str  # telemetry, status, status_batch, cmd, cmd_batch, tick, ack, presence
    key: str
    message: Message | None
    at: float  # time.time() when it arrived: latency is measured from here, not from when a loop got to it
    presence: tuple[str, bool, bool] | None = None  # (name, up, is a station) for tag "presence"


class MonitorFeed:
    """A monitor's subscriptions on one site, as `BusEvent`s in arrival order (`get`).

    `site` '*' (`ALL_SITES`) subscribes to every site's keys: a key whose site chunk is no site name
    (`SITE_PATTERN`) is refused (`bad_site`), and so is the telemetry of a site beyond the first `max_sites`
    heard from (`site_limit`), so that forged site names cannot grow a monitor without bound.
    """

    def __init__(self, session: zenoh.Session, site: str, watch: Watch = Watch(), name: str = "monitor",
                 max_sites: int = MAX_SITES) -> None:
        self.keys = keys = Keys(site)
        self.session = session
        self.watch = watch
        self.counts = SiteRejections(max_sites)
        self.inbox = Inbox(name, rejected=self.counts)
        self.all_sites = site == ALL_SITES
        self.max_sites = max_sites
        self.sites: set[str] = set()  # the sites an admitted message came from (`ALL_SITES`)
        self.q: queue.Queue[BusEvent] = queue.Queue()
        self._subs: list[zenoh.Subscriber] = []
        self._watches: list[LivelinessWatch] = []
        self._window_at = time.monotonic()
        self._site_clock = 0.0  # the latest tick's or telemetry's time (a simulated run may be stamped ahead)
        self._subscribe(keys.telemetry, Telemetry, "telemetry")
        if watch.statuses:
            self._subscribe(keys.all_status, EVStatus, "status")
            self._subscribe(keys.all_gateway_status, (EVStatusColumns, EVStatusBatch), "status_batch")
        if watch.commands:
            self._subscribe(keys.all_cmd, ChargeCommand, "cmd")
            self._subscribe(f"{keys.base}/gateway/*/cmd", (ChargeCommandColumns, ChargeCommandBatch), "cmd_batch")
        if watch.clock:
            self._subscribe(keys.clock, Tick, "tick")
            self._subscribe(keys.ack, Tick, "ack")
        if watch.presence:
            # Two watches: a station's token is alive/station/<id>, one chunk deeper than a service's.
            for expr, station in ((keys.alive("*"), False), (keys.all_station_alive, True)):
                self._watches.append(LivelinessWatch(session, expr, clock=time.time,
                                                     on_change=self._presence_handler(expr, station)))

    def _subscribe(self, key: str, model: type[Message] | tuple[type[Message], ...], tag: str) -> None:
        inbox, q = self.inbox, self.q

        clock = tag in ("telemetry", "tick")
        guard = inbox.guard
        all_sites, sites = self.all_sites, self.sites

        def on_sample(sample: zenoh.Sample) -> None:
            at = time.time()
            # `future` is judged against the wall clock (or a simulated site clock ahead of it), not against a
            # source's own last stamp: an EV's commands come hours apart while it is away, and zenoh does not
            # keep the order between keys, so the tick of the same instant may come after the command.
            guard.now = max(at, self._site_clock)
            k = str(sample.key_expr)
            if all_sites:
                site = site_of(k)
                if not re.fullmatch(SITE_PATTERN, site):
                    inbox.reject("bad_site", k, f"{site[:80]!r} is not a site name ({SITE_PATTERN})")
                    return
                if site not in sites and len(sites) >= self.max_sites:
                    inbox.reject("site_limit", k, f"already {len(sites)} sites followed")
                    return
            msg = inbox.admit(k, sample.payload.to_bytes(), model)
            if msg is None:
                return
            if all_sites:
                sites.add(site)
            if clock and msg.time > self._site_clock:
                self._site_clock = msg.time
            q.put(BusEvent(tag, k, msg, at))

        self._subs.append(self.session.declare_subscriber(key, on_sample))

    def _presence_handler(self, expr: str, station: bool) -> Callable[[str, bool, float], None]:
        def on_change(name: str, up: bool, at: float) -> None:
            self.q.put(BusEvent("presence", expr, None, at, (name, up, station)))

        return on_change

    def get(self, timeout: float | None = None) -> BusEvent:
        """The next event; raises `queue.Empty` after `timeout` seconds. Each telemetry (a step) or wall
        second opens a new flood window."""
        now = time.monotonic()
        if now - self._window_at >= WINDOW_S:
            self._new_window(now)
        ev = sliced_get(self.q, timeout)  # woken every WAKE_S: SIGTERM is handled (common.wire.bus)
        if ev.tag == "telemetry":
            self._new_window(time.monotonic())
        return ev

    def _new_window(self, now: float) -> None:
        self.inbox.new_window()
        self._window_at = now

    @property
    def rejected(self) -> dict[str, int]:
        """What this monitor refused, by reason (the aggregator's own counts come in its telemetry)."""
        return self.inbox.rejected.snapshot()

    @property
    def rejected_by_site(self) -> dict[str, dict[str, int]]:
        """The same counts by the site of the key they came on (those of no site name: by reason only)."""
        return self.counts.snapshot_by_site()

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        for w in self._watches:
            w.undeclare()
        self._subs, self._watches = [], []


def where(bus: BusConfig) -> str:
    """The endpoints a monitor connects to, as said in its messages."""
    return ", ".join(bus.connect) or "the --zenoh-config endpoints"


@contextlib.contextmanager
def open_feed(bus: BusConfig, watch: Watch = Watch(), name: str = "monitor",
              site: str | None = None) -> Iterator[MonitorFeed]:
    """A session on `bus` and a `MonitorFeed` on its site, both closed however the block ends.

    No router within `bus.connect_timeout_ms` (when not -1) raises `BusTimeoutError` saying where and
    how long the monitor waited.
    """
    with contextlib.ExitStack() as stack:
        try:
            session = stack.enter_context(open_session(bus))
        except BusTimeoutError as exc:
            if "Timeout" not in str(exc):
                raise
            raise BusTimeoutError(f"monitor: no router answered at {where(bus)} within "
                                  f"{bus.connect_timeout_ms / 1000:g} s") from None
        feed = MonitorFeed(session, site or bus.site, watch, name)
        stack.callback(feed.close)
        yield feed


# -- the terminal monitor ---------------------------------------------------------------------------


def format_line(t: Telemetry, zone: ZoneInfo) -> str:
    when = datetime.fromtimestamp(t.time, zone).strftime("%m-%d %H:%M")
    signal_kw = t.reference_kw if t.reference_kw is not None else (t.pv_kw or 0.0)
    name = "ref" if t.reference_kw is not None else "PV "
    # Two bars on one scale: the fleet (█) against the reference or PV (│ marks its end).
    scale = 30.0 / max(1.0, signal_kw, t.fleet_kw)
    bar = list("█" * round(t.fleet_kw * scale) + " " * 31)[:31]
    bar[min(30, round(signal_kw * scale))] = "│"
    rejected = f"  rejected {sum(t.rejected.values())}" if t.rejected else ""
    return (f"{when} d{t.day:<3} fleet {t.fleet_kw:7.1f} kW  {name} {signal_kw:7.1f} kW  "
            f"H [{t.n_min:>4},{t.n_max:>4}] a {t.action:>4} forced {t.forced:>3}  r {t.reward:>11.2f}  "
            f"{''.join(bar)} {t.policy}{rejected}{deviants(t)}{learning(t)}")


def learning(t: Telemetry) -> str:
    """A learning site's state (`aggregator --live --learn`): its refit, and the gate's last word."""
    ln = t.learning
    if not ln:
        return ""
    parts = [f"refit {ln['refit']}" if ln.get("refit", "idle") != "idle" else "", ln.get("gate", "")]
    return "".join(f"  {p}" for p in parts if p)


def deviants(t: Telemetry, most: int = 5) -> str:
    """The stations the closed loop does not count on (docs/ocpp.md), by id: the first `most` of each kind."""
    out = ""
    for label, ids in (("not following", t.not_following), ("not drawing", t.not_drawing)):
        if ids:
            more = f" +{len(ids) - most}" if len(ids) > most else ""
            fixed = f" ({t.fixed_kw:.1f} kW fixed)" if label == "not following" else ""
            out += f"  {label}: {', '.join(ids[:most])}{more}{fixed}"
    return out


QUIET_MIN_S = 5.0  # an adaptive quiet threshold is never shorter (a demo at speed 0 sends many messages a second)
QUIET_GAPS = 20  # telemetry gaps the adaptive threshold looks at


def quiet_after_s(gaps: Sequence[float], control_s: float, given: float | None = None) -> float:
    """Seconds without telemetry after which a site is stale: `given`, else 3 × its usual gap between telemetry
    messages (the median of `gaps`), at least QUIET_MIN_S and at most 3 control steps (the longest a live site
    is silent)."""
    if given is not None:
        return given
    longest = 3.0 * control_s
    return min(longest, max(QUIET_MIN_S, 3.0 * statistics.median(gaps))) if gaps else longest


def _add(values: Iterable[float | None]) -> float | None:
    """The sum, or None when no value is known."""
    known = [v for v in values if v is not None]
    return float(sum(known)) if known else None


def portfolio_totals(latest: Mapping[str, Mapping], stale: Iterable[str] = ()) -> dict:
    """The portfolio now from each site's latest telemetry (`Telemetry` fields): the one definition of the
    terminal's portfolio line and the web page's total. A stale site is left out (and listed under `stale`);
    the reference and the error are those of the sites that follow one (`tracking`: a PV site has none to
    miss), so that a PV site's charging is not counted against a curve it never had."""
    gone = set(stale)
    counted = [name for name in sorted(latest) if name not in gone]
    now = [latest[name] for name in counted]
    tracking = [t for t in now if t.get("reference_kw") is not None]
    return {"fleet_kw": _add(t.get("fleet_kw") for t in now),
            "reference_kw": _add(t["reference_kw"] for t in tracking),
            "pv_kw": _add(t.get("pv_kw") for t in now),
            "error_kw": _add(t["fleet_kw"] - t["reference_kw"] for t in tracking), "tracking": len(tracking),
            "headroom_kw": _add(t.get("headroom_kw") for t in now), "max_kw": _add(t.get("max_kw") for t in now),
            "limited": sum(1 for t in now if t.get("max_kw") is not None),
            "deadline_misses": int(sum(t.get("deadline_misses") or 0 for t in now)),
            "counted": counted, "stale": sorted(gone & set(latest))}


class PortfolioView:
    """Every site's latest telemetry (`--site '*'`) and the portfolio line under each (`portfolio_totals`: a site
    quiet past its threshold is left out and named stale, as on the web page). The total reference is the sum
    of the sites' references, which is the portfolio's curve wherever `evfleet portfolio` could split it within
    the sites' bands."""

    def __init__(self, control_s: float, quiet_after: float | None = None) -> None:
        self.control_s, self.quiet_after = control_s, quiet_after
        self.latest: dict[str, dict] = {}
        self.at: dict[str, float] = {}
        self.gaps: dict[str, deque[float]] = {}

    def take(self, key: str, t: Telemetry, at: float | None = None) -> str:
        site = site_of(key)
        at = time.time() if at is None else at
        if site in self.at:
            self.gaps.setdefault(site, deque(maxlen=QUIET_GAPS)).append(max(0.0, at - self.at[site]))
        self.latest[site], self.at[site] = t.model_dump(mode="json"), at
        return site

    def stale(self, now: float) -> list[str]:
        return [s for s, at in self.at.items()
                if now - at > quiet_after_s(self.gaps.get(s, ()), self.control_s, self.quiet_after)]

    def line(self, zone: ZoneInfo, now: float | None = None) -> str:
        now = time.time() if now is None else now
        tot = portfolio_totals(self.latest, self.stale(now))
        shown = [self.latest[s] for s in tot["counted"]]
        when = datetime.fromtimestamp(max(t["time"] for t in shown), zone).strftime("%m-%d %H:%M")

        def kw(name: str) -> float:
            return tot[name] or 0.0

        more = f"  headroom {kw('headroom_kw'):7.1f} kW" if tot["headroom_kw"] is not None else ""
        gone = f"  stale {', '.join(tot['stale'])}" if tot["stale"] else ""
        return (f"{when} portfolio of {len(shown)}: fleet {kw('fleet_kw'):8.1f} kW  ref {kw('reference_kw'):8.1f} kW"
                f"  error {kw('error_kw'):+8.1f} kW" + (f"  PV {kw('pv_kw'):8.1f} kW" if tot["pv_kw"] else "")
                + f"{more}  misses {tot['deadline_misses']}{gone}")


def run_monitor(bus: BusConfig, zone: ZoneInfo, count: int | None = None, idle_timeout_s: float | None = None,
                console: Console | None = None, on_ready: Callable[[str], None] | None = None,
                site: str | None = None, control_s: float = 1200.0, quiet_after: float | None = None) -> int:
    """Print one line per telemetry message; stop after `count` or `idle_timeout_s` of silence.

    `site` '*' watches every site: each line is the site's, and a portfolio line (`PortfolioView`) follows it.
    `on_ready(text)` is told, once subscribed, what the monitor waits for (key and endpoints). No
    router within `bus.connect_timeout_ms` (when not -1) raises `BusTimeoutError` saying so.
    """
    console = console or Console()
    n = 0
    portfolio = PortfolioView(control_s, quiet_after) if site == ALL_SITES else None
    with open_feed(bus, site=site) as feed:
        if on_ready is not None:
            on_ready(f"waiting for telemetry on {feed.keys.telemetry} via {where(bus)}")
        while count is None or n < count:
            try:
                ev = feed.get(timeout=idle_timeout_s)
            except queue.Empty:
                break
            assert isinstance(ev.message, Telemetry)
            n += 1
            line = format_line(ev.message, zone)
            if portfolio is not None:
                line = f"{portfolio.take(ev.key, ev.message, ev.at):<12} {line}\n{portfolio.line(zone, ev.at)}"
            console.print(line, highlight=False, markup=False, soft_wrap=True)
    return n
