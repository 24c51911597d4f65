"""Every long-running command stops on SIGTERM, SIGHUP and SIGINT within 5 s and leaves no process behind.

Each command runs as a real process carrying a mark in its environment that its children inherit, so "no
process left" is read from /proc (a child re-parented to PID 1 still carries the mark). Without a router a
client says it waits for one, then stops cleanly; with a router (one for the module) it stops once
connected; `up` stops its children on any of the three signals, and a child does not outlive `up` killed
with SIGKILL (PR_SET_PDEATHSIG, services.stopping).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from common.wire.bus import free_port

ROOT = Path(__file__).resolve().parents[2]
MARK = "EVFLEET_TEST_MARK"
STOP_S = 5.0
TINY = ("--evs", "8")

# The clients, as (name, argv without --connect); CURVE is replaced by a curve file.
CLIENTS = {
    "charger-sim": ("charger-sim", "--days", "1", *TINY),
    "pv-feed": ("pv-feed", *TINY),
    "aggregator": ("aggregator", "--policy", "greedy", *TINY),
    "monitor": ("monitor",),
    "monitor-web": ("monitor", "--web", "--listen", "127.0.0.1:0"),
    "ocpp-gateway": ("ocpp-gateway", "--listen", "ws://127.0.0.1:0"),
    "reference-feed": ("reference-feed", "--file", "CURVE"),
    "portfolio": ("portfolio", "--sites", "a,b", "--curve", "CURVE"),
}
# Each signal on a third of them: together they cover the three without tripling the processes.
SIGNALS = (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)
WAITING = [pytest.param(name, SIGNALS[i % 3], id=f"{name}-{SIGNALS[i % 3].name}") for i, name in enumerate(CLIENTS)]


class Run:
    """A command as a process of its own, marked; its output in a log file."""

    def __init__(self, args: list[str], log: Path) -> None:
        self.mark = uuid.uuid4().hex
        self.log = log
        env = {**os.environ, MARK: self.mark}
        self.proc = subprocess.Popen([sys.executable, "-m", "services", *args], cwd=log.parent, env=env,
                                     stdin=subprocess.DEVNULL, stdout=log.open("w"), stderr=subprocess.STDOUT,
                                     start_new_session=True)

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for(self, what: str, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while what not in self.text():
            assert self.proc.poll() is None, f"exited {self.proc.returncode} before {what!r}: {self.text()}"
            assert time.monotonic() < deadline, f"no {what!r} in {timeout_s:g} s: {self.text()}"
            time.sleep(0.05)

    def wait_until(self, ready, what: str, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not ready():
            assert self.proc.poll() is None, f"exited {self.proc.returncode} before {what}: {self.text()}"
            assert time.monotonic() < deadline, f"not {what} in {timeout_s:g} s: {self.text()}"
            time.sleep(0.05)

    def processes(self) -> list[int]:
        """The live processes carrying this run's mark: it and its children, wherever re-parented."""
        return marked(self.mark)

    def stop(self, sig: int) -> tuple[int | None, float]:
        """Send `sig`; (exit code, seconds until it and every child were gone), the code None past STOP_S."""
        t0 = time.monotonic()
        self.proc.send_signal(sig)
        try:
            code = self.proc.wait(STOP_S)
        except subprocess.TimeoutExpired:
            code = None
        while self.processes() and time.monotonic() - t0 < STOP_S:
            time.sleep(0.05)
        return code, time.monotonic() - t0

    def kill_all(self) -> None:
        for pid in [*self.processes(), self.proc.pid]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        self.proc.wait()


def marked(mark: str) -> list[int]:
    """Pids of the live (not zombie) processes whose environment holds MARK=mark."""
    needle = f"{MARK}={mark}".encode()
    pids = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            if needle not in Path(f"/proc/{d}/environ").read_bytes().split(b"\0"):
                continue
            if Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                continue
        except OSError:  # gone meanwhile, or not ours to read
            continue
        pids.append(int(d))
    return pids


def connected(pid: int, port: int) -> bool:
    """Whether process `pid` holds an established TCP connection to 127.0.0.1:`port`."""
    inodes = set()
    try:
        for fd in os.listdir(f"/proc/{pid}/fd"):
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
        rows = Path(f"/proc/{pid}/net/tcp").read_text().splitlines()[1:]
    except OSError:
        return False
    for row in rows:
        f = row.split()
        if f[3] == "01" and f[2] == f"0100007F:{port:04X}" and f[9] in inodes:
            return True
    return False


def _args(name: str, tmp: Path) -> list[str]:
    curve = tmp / "curve.csv"
    if not curve.exists():
        curve.write_text("00:00,10\n12:00,20\n")
    return [str(curve) if a == "CURVE" else a for a in CLIENTS[name]]


def _assert_stopped(run: Run, sig: int) -> None:
    try:
        code, took = run.stop(sig)
        left = run.processes()
        assert code == 130, f"exit {code} after {signal.Signals(sig).name}: {run.text()}"
        assert not left, f"{len(left)} process(es) left {took:.1f} s after {signal.Signals(sig).name}"
        assert took < STOP_S
        assert "Traceback" not in run.text() and "FATAL" not in run.text(), run.text()
    finally:
        run.kill_all()


def _clients(tmp: Path, endpoint: str) -> Iterator[dict[str, Run]]:
    """Every client at once on `endpoint` (a test then stops its own): a process start is most of a test."""
    runs = {name: Run([*_args(name, tmp), "--connect", endpoint], tmp / f"{name}.log") for name in CLIENTS}
    try:
        yield runs
    finally:
        for run in runs.values():
            run.kill_all()


@pytest.fixture(scope="module")
def waiting(tmp_path_factory) -> Iterator[dict[str, Run]]:
    """The clients, on a port where no router listens."""
    yield from _clients(tmp_path_factory.mktemp("waiting"), f"tcp/127.0.0.1:{free_port()}")


@pytest.fixture(scope="module")
def router(tmp_path_factory) -> Iterator[int]:
    """One router for the module's connected clients; its port."""
    port = free_port()
    run = Run(["router", "--listen", f"tcp/127.0.0.1:{port}"], tmp_path_factory.mktemp("router") / "router.log")
    try:
        run.wait_for("listening on")
        yield port
    finally:
        run.kill_all()


@pytest.fixture(scope="module")
def joined(router, tmp_path_factory) -> Iterator[tuple[int, dict[str, Run]]]:
    """The clients, on the router."""
    for runs in _clients(tmp_path_factory.mktemp("joined"), f"tcp/127.0.0.1:{router}"):
        yield router, runs


@pytest.mark.slow
@pytest.mark.parametrize(("name", "sig"), WAITING)
def test_without_a_router_a_client_says_it_waits_then_stops_cleanly(name, sig, waiting) -> None:
    run = waiting[name]
    run.wait_for("waiting for the router")
    _assert_stopped(run, sig)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CLIENTS))
def test_a_connected_client_stops_on_sigterm(name, joined) -> None:
    port, runs = joined
    run = runs[name]
    run.wait_until(lambda: connected(run.proc.pid, port), "connected to the router")
    time.sleep(0.3)  # past the session's set-up, into the command's loop
    _assert_stopped(run, signal.SIGTERM)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=lambda s: s.name)
def test_the_router_stops_on_a_signal(sig, tmp_path) -> None:
    run = Run(["router", "--listen", f"tcp/127.0.0.1:{free_port()}"], tmp_path / "out.log")
    run.wait_for("listening on")
    _assert_stopped(run, sig)


# `up` paced (600× real time: a simulated step a second) so that the run is still on when stopped.
UP = ("up", "--case", "load", "--policy", "greedy", "--days", "2", "--speed", "600", *TINY)
UPS = {"up": (UP, 5), "up-sites": ((*UP, "--sites", "2"), 8)}  # argv, processes: up, router(s), 3 a site


def _started(name: str, tmp: Path) -> Run:
    """`up` (or a mesh) with every service connected to its router."""
    args, n = UPS[name]
    run = Run([*args, "--out", str(tmp / "out")], tmp / "up.log")
    run.wait_for("watch it live")
    port = int(re.search(r"tcp/127\.0\.0\.1:(\d+)", run.text()).group(1))
    services = n - 2  # all but `up` and the router
    run.wait_until(lambda: sum(connected(p, port) for p in run.processes()) >= services,
                   f"{services} services connected", 60)
    time.sleep(0.5)  # into their loops
    return run


@pytest.mark.slow
@pytest.mark.parametrize(("name", "sig"), [("up", signal.SIGTERM), ("up-sites", signal.SIGHUP)],
                         ids=["up-SIGTERM", "up-sites-SIGHUP"])
def test_up_stops_every_child_on_a_signal(name, sig, tmp_path) -> None:
    run = _started(name, tmp_path)
    _assert_stopped(run, sig)
    assert "interrupted; services stopped" in run.text()


@pytest.mark.slow
def test_no_child_outlives_up_killed_with_sigkill(tmp_path) -> None:
    run = _started("up", tmp_path)
    try:
        children = len(run.processes()) - 1
        run.proc.kill()
        run.proc.wait()
        deadline = time.monotonic() + STOP_S
        while run.processes() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert children == 4 and run.processes() == [], f"{len(run.processes())} of {children} children left"
    finally:
        run.kill_all()


@pytest.mark.slow
def test_the_web_monitor_stops_cleanly_after_its_router_died(tmp_path) -> None:
    port = free_port()
    router = Run(["router", "--listen", f"tcp/127.0.0.1:{port}"], tmp_path / "router.log")
    try:
        router.wait_for("listening on")
        run = Run([*CLIENTS["monitor-web"], "--connect", f"tcp/127.0.0.1:{port}"], tmp_path / "web.log")
        run.wait_for("subscribed to")
    finally:
        router.kill_all()
    time.sleep(0.2)  # zenoh is reconnecting: the moment it aborted at ("FATAL: exception not rethrown")
    _assert_stopped(run, signal.SIGTERM)


EXIT_SCRIPT = """
import gc, sys, threading, time
from common.wire import bus

class SlowToDie:
    def __del__(self):
        time.sleep(1.0)  # the interpreter's last collection lasts; the callback thread wakes meanwhile

gc.set_threshold(0)  # nothing collected before finalisation
cycle = SlowToDie(); cycle.me = cycle; del cycle
entered = threading.Event()

def body():
    with bus.open_session(bus.router_config(f"tcp/127.0.0.1:{bus.free_port()}")) as z:
        sub = z.declare_subscriber("t/x", lambda s: (entered.set(), time.sleep(0.3)))
        z.put("t/x", b"1")
        entered.wait(5)
        sub.undeclare()

t = threading.Thread(target=body, daemon=True)  # zenoh's callback thread is then a daemon one too
t.start()
t.join()
if sys.argv[1] == "unhooked":
    import atexit
    atexit.unregister(bus.wait_for_callback_threads)
"""


# From Python 3.14 a thread entering a finalising interpreter hangs instead of exiting: no abort to show.
@pytest.mark.parametrize("hook", ["hooked", pytest.param("unhooked", marks=pytest.mark.skipif(
    sys.version_info >= (3, 14), reason="Python 3.14 hangs such a thread instead of exiting it"))])
def test_a_process_exits_cleanly_while_a_zenoh_callback_thread_is_ending(hook) -> None:
    r = subprocess.run([sys.executable, "-c", EXIT_SCRIPT, hook], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    if hook == "hooked":
        assert r.returncode == 0, (r.returncode, r.stderr)
    else:  # the control: the abort the hook prevents (a callback thread pthread_exit-ed through zenoh's frames)
        assert r.returncode == -signal.SIGABRT, (r.returncode, r.stderr)
