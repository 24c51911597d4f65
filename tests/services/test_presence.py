"""Presence (issue 6, item 2): liveliness tokens tell the live aggregator which stations are gone.

The end-to-end tests use real processes: the router (`python -m services router`) and two stations
(`tests/services/station_proc.py`, plain zenoh) as subprocesses, the live aggregator in a thread of this
process (as tests/services/test_live.py does), a watcher session here reading telemetry and commands. The
bookkeeping itself (`PresenceState`) is tested alone with a fake clock.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from services.aggregator.presence import PresenceState

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]  # the repository: from tests/, `python -m services` would find the test package
SITE = "presence"
PERIOD = 0.25
DETECT_S = 0.2  # allowance for the router to see a killed station's connection reset (measured: ~2 ms)

# -- the bookkeeping alone ---------------------------------------------------------------------


def test_a_token_absent_longer_than_the_grace_is_gone_and_its_return_clears_it():
    p = PresenceState(grace_s=10.0)
    p.router_link("r", True, 0.0)
    p.token("a", True, 0.0)
    p.token("b", True, 0.0)
    p.token("a", False, 5.0)
    assert p.gone(14.9) == set() and p.absent(14.9) == {"a": pytest.approx(9.9)}
    assert p.gone(15.1) == {"a"}
    p.token("a", False, 12.0)  # a repeated deletion does not restart the count
    assert p.gone(15.1) == {"a"}
    p.token("a", True, 16.0)
    assert p.gone(100.0) == set() and p.present == {"a", "b"}
    assert "never-declared" not in p.gone(1e9)  # a source without a token is not tracked


def test_a_router_outage_is_not_counted_as_absence():
    p = PresenceState(grace_s=10.0)
    p.router_link("r1", True, 0.0)
    for s in ("a", "b", "c"):
        p.token(s, True, 0.0)
    p.token("c", False, 1.0)  # c died long before the outage: its count goes on
    p.token("a", False, 99.999)  # the token deletions may come just before the link's own event
    p.router_link("r1", False, 100.0)
    p.token("b", False, 100.001)
    assert not p.link_up and p.outages == 1
    assert p.gone(130.0) == {"c"}  # on hold: frozen as of the outage, nobody new
    p.router_link("r2", True, 130.0)  # the restarted router (a new zenoh id)
    assert p.link_up and p.last_outage_s == pytest.approx(30.0)
    assert p.gone(130.0) == {"c"}
    p.token("b", True, 130.01)  # the tokens come back as the stations reconnect
    assert p.gone(139.9) == {"c"}  # a: 1 ms before + 9.9 s after the outage, still within the grace
    assert p.gone(140.1) == {"a", "c"}


def test_without_a_router_there_is_no_link_to_lose():
    p = PresenceState(grace_s=1.0)  # a peer-mode aggregator: grace only
    p.token("a", True, 0.0)
    p.token("a", False, 1.0)
    assert p.link_up and p.gone(2.5) == {"a"}
    with pytest.raises(ValueError):
        PresenceState(grace_s=-1.0)


def test_the_live_loop_drops_flags_and_logs_each_change_once():
    from common.control.registry import make_policy
    from common.model.config import Case, Config
    from common.wire.messages import EVStatus
    from services.aggregator.core import AggregatorCore
    from services.aggregator.live import _PresenceLog

    core = AggregatorCore(Config(), Case.load, make_policy("greedy"))
    now = time.time()
    for i, station in enumerate(["s1", "s1", "s2"]):
        core.on_status(EVStatus(seq=i, time=now, ev_id=f"ev-{i}", station_id=station, plugged=True,
                                departure=now + 3600, energy_needed_kwh=4.0, energy_to_full_kwh=6.0,
                                power_kw=0.0, max_power_kw=5.0))
    core.control_live(now, 90.0)
    lines: list[str] = []
    log, p = _PresenceLog(2.0, lines.append), PresenceState(2.0)
    p.router_link("r", True, 0.0)
    p.token("s1", True, 0.0)
    p.token("s2", True, 0.0)
    p.token("s1", False, 1.0)
    assert log.apply(core, p, 2.0) == set() and "stations" not in core.flags and lines == []
    for t in (3.5, 4.0, 5.0, 6.0):  # gone from 3 s on: one line, however many steps
        assert log.apply(core, p, t) == {"s1"}
    assert core.flags["stations"] == "1 gone > 2 s: s1"
    assert int(core.view.plugged.sum()) == 1 and core.control_live(now + 6, 90.0).n_commands == 1
    assert lines == ["aggregator: presence: station s1 gone (no liveliness token for > 2 s): 2 plugged EV(s) now "
                     "unavailable"]
    p.router_link("r", False, 7.0)
    log.apply(core, p, 8.0)
    log.apply(core, p, 9.0)
    p.router_link("r2", True, 10.0)
    p.token("s1", True, 10.1)
    log.apply(core, p, 11.0)
    log.apply(core, p, 12.0)
    assert "stations" not in core.flags
    assert lines[1:] == [
        "aggregator: presence: router link lost; station absence not counted until it is back",
        "aggregator: presence: station s1 back (token returned; EVs count again as they report)",
        "aggregator: presence: router link back after 3.0 s without it",
    ]


# -- real processes ----------------------------------------------------------------------------


# zenoh's reconnection backoff, faster than its default (1 s doubling to 4 s): every client is back
# within 0.5 s of the router listening again, so they reconnect together.
FAST_RETRY = json.dumps({"period_init_ms": 200, "period_max_ms": 500, "period_increase_factor": 2})


def _client_config(endpoint: str, retry: str | None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/timeout_ms", "-1")
    if retry is not None:
        conf.insert_json5("connect/retry", retry)
    return conf


def _bus(endpoint: str, retry: str | None):
    """The aggregator's BusConfig, with `connect/retry` on top when given (BusConfig has no such field)."""
    from common.wire.bus import BusConfig

    if retry is None:
        return BusConfig(connect=(endpoint,), site=SITE)

    class RetryBus(BusConfig):
        def zenoh_config(self) -> zenoh.Config:
            conf = super().zenoh_config()
            conf.insert_json5("connect/retry", retry)
            return conf

    return RetryBus(connect=(endpoint,), site=SITE)


class Site:
    """A router, stations, the live aggregator and a watcher; every child process is in `procs`."""

    def __init__(self, tmp: Path, procs: list[subprocess.Popen], grace_s: float, retry: str | None = None) -> None:
        from common.wire.bus import free_port

        self.tmp, self.procs, self.grace_s, self.retry = tmp, procs, grace_s, retry
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.lock = threading.Lock()
        self.tel: list[dict] = []
        self.cmds: list[dict] = []
        self.steps: list[tuple[float, int, dict[str, str]]] = []  # (monotonic, n_plugged, flags) of each step
        self.router_up: list[float] = []  # monotonic instants the watcher's router link came up
        self.stop = threading.Event()
        self.result: dict = {}
        self.agg: threading.Thread | None = None
        self.watch: zenoh.Session | None = None

    def start_router(self) -> subprocess.Popen:
        log = (self.tmp / f"router-{len(self.procs)}.log").open("w")
        p = subprocess.Popen([sys.executable, "-m", "services", "router", "--listen", self.endpoint], cwd=REPO,
                             stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        self.procs.append(p)
        return p

    def start_station(self, station: str, evs: int) -> subprocess.Popen:
        p = subprocess.Popen([sys.executable, str(HERE / "station_proc.py"), "--connect", self.endpoint,
                              "--site", SITE, "--station", station, "--evs", str(evs),
                              *(["--retry", self.retry] if self.retry else [])], cwd=REPO,
                             stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True, start_new_session=True)
        self.procs.append(p)
        ready = threading.Event()
        threading.Thread(target=lambda: p.stdout.readline() == "ready\n" and ready.set(), daemon=True).start()
        assert ready.wait(30), f"station {station} did not start"
        return p

    def start(self) -> None:
        from common.control.registry import make_policy
        from common.model.config import Case, Config
        from services.aggregator.live import LiveOptions, run_live

        self.start_router()
        self.watch = zenoh.open(_client_config(self.endpoint, self.retry))  # waits for the router
        self.watch.info.declare_transport_events_listener(self._on_transport, history=True)
        self.watch.declare_subscriber(f"evfleet/{SITE}/telemetry", self._into(self.tel))
        self.watch.declare_subscriber(f"evfleet/{SITE}/cmd/*", self._into(self.cmds))
        alive = threading.Event()
        tok = self.watch.liveliness().declare_subscriber(f"evfleet/{SITE}/alive/aggregator",
                                                         lambda s: alive.set(), history=True)

        def on_step(core) -> None:
            with self.lock:
                self.steps.append((time.monotonic(), int(core.view.plugged.sum()), dict(core.flags)))

        opts = LiveOptions(period_s=PERIOD, stop=self.stop, presence_grace_s=self.grace_s)
        self.agg = threading.Thread(target=lambda: self.result.setdefault("steps", run_live(
            Config(), _bus(self.endpoint, self.retry), Case.load, make_policy("greedy"), opts,
            on_step=on_step)), daemon=True)
        self.agg.start()
        assert alive.wait(30), "the aggregator did not come up"
        tok.undeclare()

    def close(self) -> None:
        self.stop.set()
        if self.agg is not None:
            self.agg.join(30)
        if self.watch is not None:
            self.watch.close()

    def _into(self, out: list):
        def on_sample(sample: zenoh.Sample) -> None:
            m = msgpack.unpackb(sample.payload.to_bytes())
            m["_at"] = time.monotonic()
            with self.lock:
                out.append(m)
        return on_sample

    def _on_transport(self, event: zenoh.TransportEvent) -> None:
        if event.kind == zenoh.SampleKind.PUT:
            self.router_up.append(time.monotonic())

    def wait_tel(self, pred, timeout: float, after: float = 0.0) -> dict:
        """The first telemetry message received after monotonic `after` that satisfies `pred`."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                for t in self.tel:
                    if t["_at"] > after and pred(t):
                        return t
            time.sleep(0.02)
        with self.lock:
            last = self.tel[-1] if self.tel else None
        raise AssertionError(f"no such telemetry in {timeout:g} s; last: {last}")

    def commanded(self, since_wall: float) -> set[str]:
        """EVs that received a command of a control step at or after wall time `since_wall`."""
        with self.lock:
            return {c["ev_id"] for c in self.cmds if c["time"] >= since_wall}


A_EVS = {"wb-a-ev-0", "wb-a-ev-1"}
B_EVS = {"wb-b-ev-0", "wb-b-ev-1", "wb-b-ev-2"}


@pytest.fixture
def procs():
    started: list[subprocess.Popen] = []
    yield started
    for p in started:  # every child, whatever the test did to it
        if p.poll() is None:
            p.kill()
        p.wait(10)
        if p.stdout is not None:
            p.stdout.close()


def _up(site: Site) -> tuple[subprocess.Popen, subprocess.Popen]:
    a, b = site.start_station("wb-a", 2), site.start_station("wb-b", 3)
    tel = site.wait_tel(lambda t: t["n_plugged"] == 5, timeout=20)
    site.wait_tel(lambda t: t["time"] > tel["time"] + PERIOD, timeout=10)  # one more step out
    assert site.commanded(tel["time"]) == A_EVS | B_EVS
    return a, b


@pytest.mark.slow
def test_a_killed_station_is_gone_within_a_step_after_the_grace_and_back_when_restarted(tmp_path, procs, capfd):
    grace = 1.0
    site = Site(tmp_path, procs, grace)
    try:
        site.start()
        a, _b = _up(site)
        m_kill, t_kill = time.monotonic(), time.time()
        a.kill()
        a.wait(10)
        gone = site.wait_tel(lambda t: t["n_plugged"] == 3, timeout=grace + 10)
        assert "wb-a" in gone["flags"]["stations"] and "wb-b" not in gone["flags"]["stations"]
        assert gone["flags"]["stations"].startswith(f"1 gone > {grace:g} s")
        latency = gone["time"] - t_kill
        with site.lock:
            steps = list(site.steps)
        # Held during the grace, out from the first control step after it (a station's last statuses
        # stand until then: a router restart must not empty the fleet).
        assert all(n == 5 and "stations" not in f for m, n, f in steps if m_kill < m < m_kill + grace)
        assert all(n == 3 and "stations" in f for m, n, f in steps if m > m_kill + grace + DETECT_S and m < gone["_at"])
        assert grace <= latency <= grace + DETECT_S + PERIOD + 0.3, latency  # + scheduling slack (steps: exact)
        site.wait_tel(lambda t: t["time"] > gone["time"] + 3 * PERIOD, timeout=10)
        assert site.commanded(gone["time"]) == B_EVS  # nothing to a dead station's EVs, the others still commanded

        m_restart = time.monotonic()
        site.start_station("wb-a", 2)
        back = site.wait_tel(lambda t: t["n_plugged"] == 5 and "stations" not in t["flags"], timeout=20,
                             after=m_restart)
        site.wait_tel(lambda t: t["time"] > back["time"] + PERIOD, timeout=10)
        assert site.commanded(back["time"]) == A_EVS | B_EVS
        with capfd.disabled():  # the timings, for the record (pytest -s)
            print(f"\npresence: kill -9 → gone in telemetry after {latency:.2f} s (grace {grace:g} s, "
                  f"period {PERIOD} s); restarted station back after {back['_at'] - m_restart:.2f} s")
    finally:
        site.close()
    assert not site.agg.is_alive() and site.result["steps"] > 0
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if "presence:" in ln]
    assert [ln for ln in lines if " gone " in ln] == [
        f"aggregator: presence: station wb-a gone (no liveliness token for > {grace:g} s): 2 plugged EV(s) now "
        "unavailable"], lines
    assert len([ln for ln in lines if "station wb-a back" in ln]) == 1, lines


def _restart_router(site: Site, procs: list[subprocess.Popen], grace: float, down_s: float = 2.0) -> str:
    """kill -9 the router, start it again on the same port `down_s` later; check that nobody is declared
    gone and that control resumes for every EV. Returns the timings, for the record."""
    _up(site)
    router = procs[0]
    m_down, t_down = time.monotonic(), time.time()
    router.kill()
    router.wait(10)
    time.sleep(down_s)
    m_restart = time.monotonic()
    site.start_router()
    back = site.wait_tel(lambda t: True, timeout=30, after=m_restart)
    assert site.router_up and site.router_up[-1] > m_restart
    reconnect_s = site.router_up[-1] - m_restart
    # Watch well past the grace: nobody is declared gone, control goes on for every EV.
    end = site.wait_tel(lambda t: t["_at"] > back["_at"] + grace + 4 * PERIOD, timeout=grace + 10)
    with site.lock:
        after = [t for t in site.tel if t["_at"] >= back["_at"]]
        steps = list(site.steps)
    assert after and all(t["n_plugged"] == 5 and "stations" not in t["flags"] for t in after), after[-1]
    first_full = next(m for m, n, _ in steps if n == 5)
    # ... nor during the outage (those steps' telemetry went nowhere, so the core's own record).
    assert all(n == 5 and "stations" not in f for m, n, f in steps if m >= first_full)
    assert site.commanded(t_down + down_s) == A_EVS | B_EVS
    assert end["time"] > back["time"]
    return (f"router down {m_restart - m_down:.1f} s; watcher's link back {reconnect_s:.2f} s after the restart "
            f"(first telemetry {back['_at'] - m_restart:.2f} s, outage as a client saw it "
            f"{site.router_up[-1] - m_down:.2f} s)")


def _no_one_gone(capfd) -> None:
    lines = [ln for ln in capfd.readouterr().err.splitlines() if "presence:" in ln]
    assert not [ln for ln in lines if " gone " in ln], lines
    assert any("router link lost" in ln for ln in lines) and any("router link back" in ln for ln in lines), lines


@pytest.mark.slow
@pytest.mark.parametrize(("grace", "retry", "label"), [
    # zenoh's default reconnection (what the services run with). The grace is longer than the 2 s
    # the router is down, and than the up to 4 s (the backoff's period_max_ms) by which a station may
    # reconnect after the aggregator should the router come up between their retries.
    (5.0, None, "default retry"),
    # The hold-off: the grace (1.5 s) is shorter than the outage (2 s down + the router's start-up +
    # reconnection), so a grace alone would declare both stations gone; absence is not counted while
    # the aggregator has no router link. Fast retry, so that every client reconnects within 0.5 s.
    (1.5, FAST_RETRY, "fast retry"),
], ids=["grace-longer-than-outage", "outage-longer-than-grace"])
def test_a_router_restart_is_not_taken_for_every_station_dying(grace, retry, label, tmp_path, procs, capfd):
    site = Site(tmp_path, procs, grace, retry=retry)
    try:
        site.start()
        timings = _restart_router(site, procs, grace)
        with capfd.disabled():
            print(f"\npresence, {label}: {timings}")
    finally:
        site.close()
    _no_one_gone(capfd)
