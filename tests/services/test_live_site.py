"""`aggregator --live` against hand-driven gateways of plain zenoh + msgpack (none of evfleet's code on their
side): recovery through the stations' queryable, arrivals between decisions, drivers who stay on or leave
early, and a forged stamp that must not lock an EV's key."""

from __future__ import annotations

import contextlib
import queue
import threading
import time

import msgpack
import pytest
import zenoh

from tests.conftest import plain_session

pytestmark = pytest.mark.slow

SITE = "livesite"


def _status(seq: int, ev: str, t: float, **over) -> dict:
    return {"v": 1, "seq": seq, "time": t, "ev_id": ev, "station_id": f"wb-{ev}", "plugged": True,
            "departure": t + 8 * 3600, "energy_needed_kwh": 10.0, "energy_to_full_kwh": 30.0, "power_kw": 0.0,
            "max_power_kw": 11.0, "soc": None} | over


class LiveSite:
    """A router, `run_live` in a thread, and a plain session for the test's gateways and observers."""

    def __init__(self, period_s: float, policy: str = "latest", config=None) -> None:
        from common.model.config import Config
        from common.wire.bus import free_port, open_session, router_config

        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.period_s, self.policy = period_s, policy
        self.config = config or Config()
        self.stop = threading.Event()
        self.cores: list = []
        self.result: dict = {}
        self._stack = contextlib.ExitStack()
        self._stack.enter_context(open_session(router_config(self.endpoint)))
        self.z = self._stack.enter_context(plain_session(self.endpoint))
        self.cmds: queue.Queue = queue.Queue()
        self.tel: queue.Queue = queue.Queue()
        self.z.declare_subscriber(f"evfleet/{SITE}/cmd/*",
                                  lambda s: self.cmds.put(msgpack.unpackb(s.payload.to_bytes())))
        self.z.declare_subscriber(f"evfleet/{SITE}/telemetry",
                                  lambda s: self.tel.put(msgpack.unpackb(s.payload.to_bytes())))
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        from common.control.registry import make_policy
        from common.model.config import Case
        from common.wire.bus import BusConfig
        from services.aggregator.live import LiveOptions, run_live

        alive = threading.Event()
        self._alive = self.z.liveliness().declare_subscriber(f"evfleet/{SITE}/alive/aggregator",
                                                             lambda s: alive.set(), history=True)
        opts = LiveOptions(period_s=self.period_s, stop=self.stop, query_timeout_s=1.0)
        self._thread = threading.Thread(target=lambda: self.result.setdefault("steps", run_live(
            self.config, BusConfig(connect=(self.endpoint,), site=SITE), Case.load, make_policy(self.policy), opts,
            on_step=self.cores.append)), daemon=True)
        self._thread.start()
        assert alive.wait(30), "the aggregator did not come up"

    def put(self, key: str, fields: dict) -> None:
        self.z.put(f"evfleet/{SITE}/{key}", msgpack.packb(fields), congestion_control=zenoh.CongestionControl.BLOCK)

    def command(self, ev: str, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            with contextlib.suppress(queue.Empty):
                cmd = self.cmds.get(timeout=left)
                if cmd["ev_id"] == ev:
                    return cmd
        raise AssertionError(f"no command for {ev} within {timeout:g} s")

    def telemetry(self, until, timeout: float = 30.0) -> dict:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            with contextlib.suppress(queue.Empty):
                tel = self.tel.get(timeout=left)
                if until(tel):
                    return tel
        raise AssertionError("no such telemetry")

    def close(self) -> None:
        self.stop.set()
        if self._thread is not None:
            self._thread.join(30)
            assert not self._thread.is_alive()
        self._stack.close()


@pytest.fixture
def site(request):
    s = LiveSite(**getattr(request, "param", {"period_s": 30.0}))
    yield s
    s.close()


def test_a_restarted_aggregator_recovers_the_fleet_through_the_queryable_and_decides_at_once(site):
    """A wallbox that reports every 25 s (here: once, before the aggregator starts) serves its latest status on
    its key's queryable. The aggregator asks at start and commands it within a second, not at its next report
    or the next control step (30 s away)."""
    now = time.time()
    latest = msgpack.packb(_status(7, "ev-a", now, departure=now + 600, energy_needed_kwh=8.0))  # critical
    key = f"evfleet/{SITE}/ev/ev-a/status"
    site.z.declare_queryable(f"evfleet/{SITE}/ev/ev-a/status", lambda q: q.reply(key, latest))
    t0 = time.monotonic()
    site.start()
    cmd = site.command("ev-a", timeout=10)
    assert time.monotonic() - t0 < 5 and cmd["power_kw"] == 11.0 and cmd["forced"] is True


def test_an_ev_plugged_in_between_decisions_is_commanded_at_once_not_left_on_the_fail_safe(site):
    site.start()
    now = time.time()
    site.put("ev/ev-b/status", _status(0, "ev-b", now))
    t0 = time.monotonic()
    cmd = site.command("ev-b", timeout=10)
    assert time.monotonic() - t0 < 3  # the control step is 30 s away
    assert cmd["power_kw"] == 0.0 and cmd["forced"] is False and cmd["valid_until"] > now


@pytest.mark.parametrize("site", [{"period_s": 0.3}], indirect=True)
def test_drivers_who_stay_on_or_leave_early_are_measured_from_the_statuses(site):
    site.start()
    now = time.time()
    # ev-late stays 30 min past its declared departure; ev-early leaves 3 h before it with 4 kWh missing.
    site.put("ev/ev-late/status", _status(0, "ev-late", now, departure=now - 1800, energy_needed_kwh=2.0))
    site.put("ev/ev-early/status", _status(0, "ev-early", now, departure=now + 3 * 3600, energy_needed_kwh=6.0))
    late = site.command("ev-late", timeout=10)
    assert late["power_kw"] == 11.0 and late["forced"] is True  # due now: critical while it needs energy
    site.telemetry(lambda t: t["overstays"] == 1 and t["n_plugged"] == 2)
    t = time.time()
    site.put("ev/ev-early/status", _status(1, "ev-early", t, plugged=False, departure=None, energy_needed_kwh=4.0,
                                           energy_to_full_kwh=None))
    tel = site.telemetry(lambda t: t["departures"] == 1)
    assert (tel["left_early"], tel["left_early_kwh"], tel["deadline_misses"], tel["overstays"]) == (1, 4.0, 0, 1)


@pytest.mark.parametrize("site", [{"period_s": 0.3}], indirect=True)
def test_one_forged_stamp_does_not_lock_an_evs_key(site):
    """A status with seq 2⁶³−1 stamped 10 min ahead (within the tolerated skew, so accepted) must not make the
    good statuses after it `out_of_order`; one stamped beyond the skew (two control steps) is `future`."""
    site.start()
    key = "ev/ev-f/status"
    now = time.time()
    site.put(key, _status(0, "ev-f", now, energy_needed_kwh=10.0))
    site.telemetry(lambda t: t["n_plugged"] == 1)
    site.put(key, _status(2**63 - 1, "ev-f", now + 600, energy_needed_kwh=1.0))
    for seq in range(1, 6):  # the wallbox goes on: 9, 8, 7, … kWh still needed
        time.sleep(0.1)
        site.put(key, _status(seq, "ev-f", time.time(), energy_needed_kwh=10.0 - seq))
    site.put(key, _status(99, "ev-f", time.time() + 3 * 3600, energy_needed_kwh=0.5))  # beyond the skew
    tel = site.telemetry(lambda t: t["rejected"].get("future", 0) >= 1)
    assert "out_of_order" not in tel["rejected"]
    time.sleep(2 * site.period_s)
    core = site.cores[-1]
    assert core.view.energy_needed_kwh[core.intake.slot_of["ev-f"]] == 5.0  # the last good status stands
