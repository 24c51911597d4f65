"""`evfleet up`: a router and the three services as separate processes, run, stopped cleanly.

Children are started with `subprocess` (never forked from a process holding a zenoh session),
each in its own session so that Ctrl-C reaches only `up`, which then stops them in order:
SIGTERM (they close their sessions in `finally`), then SIGKILL after a grace period. `up` stops them
so on SIGINT, SIGTERM and SIGHUP alike (services.stopping), and a child gets SIGTERM from the kernel
when `up` dies without a chance to (kill -9: PR_SET_PDEATHSIG). Every child talks to the router on
127.0.0.1 at a free port, so parallel runs never meet.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import date
from pathlib import Path

from common.model.config import Case
from services.stopping import child_env, signals_held

GRACE_S = 5.0
BUS_ENV = ("EVFLEET_USER", "EVFLEET_PASSWORD", "EVFLEET_PASSWORD_FILE", "EVFLEET_TLS_CA", "EVFLEET_TLS_CERT",
           "EVFLEET_TLS_KEY", "EVFLEET_ZENOH_CONFIG", "EVFLEET_CONNECT", "EVFLEET_LISTEN", "EVFLEET_SITE")


@dataclass
class UpOptions:
    case: Case
    policy: str | None
    model: Path | None
    days: int
    speed: float
    out: Path
    seed: int | None = None
    evs: int | None = None
    batch: bool = False
    port: int | None = None
    config: Path | None = None
    site: str = "up"
    timeout_s: float | None = None  # whole-run limit (tests); None: no limit
    learn: tuple[str, int, int, float] | None = None  # --learn: (regressor, trees, iterations, gamma)
    stations: str = "sim"  # ocpp / ocpp16: the simulated stations as OCPP 2.0.1 / 1.6 charge points of an ocpp-gateway
    misfits: tuple[int, int, int] = (0, 0, 0)  # OCPP stations: --a-only, --not-following, --not-drawing
    ack_timeout_s: float | None = None  # the stations' wait for an ack (None: charger-sim's, an hour with learn)
    start_timeout_s: float | None = None  # the stations' wait for the other services at the start (None: 60 s)
    sessions: Path | None = None  # --sessions: a recorded-sessions replay is the fleet (docs/design.md §9.6)
    replay: bool = False  # the fleet is a sessions replay (from --sessions or the config file's fleet.source)
    start: date | None = None  # --start: its first day
    drivers: str | None = None  # --drivers: the aggregator's driver model (fit, none, or a drivers.npz)
    # The purchased curve: "sim" (the simulator publishes the case's), a curve file (the aggregator's --reference),
    # or "openadr" (a lab VTN sends the case's curve to an openadr-ven, which publishes it; docs/openadr.md).
    reference: str = "sim"


class ServiceError(RuntimeError):
    """A child process failed; the message names it and quotes its last log line."""


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "services", *args]


def _common(opts: UpOptions, endpoints: list[str]) -> list[str]:
    args = ["--site", opts.site]
    for endpoint in endpoints:  # in order: a client fails over to the next router (docs/deploy.md)
        args += ["--connect", endpoint]
    if opts.config is not None:
        args += ["--config", str(opts.config)]
    if opts.seed is not None:
        args += ["--seed", str(opts.seed)]
    if opts.evs is not None:
        args += ["--evs", str(opts.evs)]
    if opts.sessions is not None:
        args += ["--sessions", str(opts.sessions)]
    if opts.start is not None:
        args += ["--start", opts.start.isoformat()]
    return args


def local_endpoint(port: int) -> str:
    """The loopback endpoint of `up`'s router on `port`."""
    return f"tcp/127.0.0.1:{port}"


def monitor_command(site: str, port: int, web: bool = False) -> str:
    """The `evfleet monitor` invocation that watches the run of `up` on `site` and `port` (`web`: the live page)."""
    return f"evfleet monitor{' --web' if web else ''} --connect {local_endpoint(port)} --site {site}"


WATCH_AFTER_S = 2.0  # a run still going this long is worth watching: only then is it said how


class WatchHint:
    """Says once, on stderr, how to watch a run of `up` — the terminal monitor and the live page — if the run is
    still going `WATCH_AFTER_S` after it began (a lockstep run over in a second has nothing to watch, and its
    router's port is gone by the time one reads the line). `poll()` from the run's poll loop."""

    def __init__(self, site: str, port: int, say: Callable[[str], None]) -> None:
        self.lines = [f"watch it live: {monitor_command(site, port)}",
                      f"  or in a browser: {monitor_command(site, port, web=True)} (it prints the page's URL)"]
        self.say = say
        self.started = time.monotonic()
        self.said = False

    def poll(self) -> None:
        if not self.said and time.monotonic() - self.started >= WATCH_AFTER_S:
            self.said = True
            for line in self.lines:
                self.say(line)


def router_command(listen: str, connect: list[str] | tuple[str, ...] = (), config: Path | None = None) -> list[str]:
    """`evfleet router` on `listen`, meshed with the routers at `connect` (already up: it waits for them)."""
    args = ["router", "--listen", listen]
    for endpoint in connect:
        args += ["--connect", endpoint]
    if config is not None:
        args += ["--config", str(config)]
    return _cmd(*args)


def service_commands(opts: UpOptions, port: int) -> dict[str, list[str]]:
    """The `evfleet` invocations `up` starts, in start order (the simulator last: it waits for the others)."""
    return {"router": router_command(local_endpoint(port), config=opts.config),
            **site_commands(opts, [local_endpoint(port)])}


def site_commands(opts: UpOptions, endpoints: list[str]) -> dict[str, list[str]]:
    """One site's services (aggregator, PV feed, stations) on the routers at `endpoints`, in start order."""
    common = _common(opts, endpoints)
    choice = ["--policy", opts.policy] if opts.policy is not None else ["--model", str(opts.model)]
    sim = ["charger-sim", "--days", str(opts.days), "--speed", repr(opts.speed), "--case", opts.case.value, *common]
    if opts.batch:
        sim.append("--batch")
    sim += ["--sessions-out", str(opts.out)]  # a sessions replay: the stations own its truth, and write its figures
    agg = ["aggregator", "--case", opts.case.value, *choice, "--out", str(opts.out), *common]
    if opts.drivers is not None:
        agg += ["--drivers", opts.drivers]
    if opts.learn is not None:
        regressor, trees, iterations, gamma = opts.learn
        # Lockstep (--speed 0): a day's first decision waits for the refit, so the simulator waits
        # for its ack longer; paced runs never wait for a refit.
        agg += ["--learn", "--regressor", regressor, "--trees", str(trees), "--iterations", str(iterations),
                "--gamma", repr(gamma), "--sync-refit" if opts.speed == 0 else "--no-sync-refit"]
        sim += ["--ack-timeout", "3600"]
    if opts.ack_timeout_s is not None:
        sim += ["--ack-timeout", repr(opts.ack_timeout_s)]
    if opts.start_timeout_s is not None:
        sim += ["--start-timeout", repr(opts.start_timeout_s)]
    sim += ["--stats", str(opts.out / "logs" / "charger_sim_stats.json")]  # the stations' counters (logs/)
    commands = {
        "aggregator": _cmd(*agg),
        "pv_feed": _cmd("pv-feed", *common),
        "charger_sim": _cmd(*sim),
    }
    if opts.reference != "sim":
        commands = _with_reference(commands, opts, common, sim, agg)
    if opts.stations in ("ocpp", "ocpp16"):
        commands = _with_ocpp(commands, opts, endpoints, sim)
    return commands


# What `up` starts besides the site's services that runs until stopped, as the router does.
LONG_RUNNING = ("router", "openadr_vtn", "openadr_ven")


def _with_reference(commands: dict[str, list[str]], opts: UpOptions, common: list[str], sim: list[str],
                    agg: list[str]) -> dict[str, list[str]]:
    """`--reference FILE|openadr`: the simulator publishes no curve; the aggregator reads the file, or a lab VTN
    sends the case's curve to a VEN that publishes it, and the stations wait for the VEN to be enrolled."""
    from common.wire.bus import free_port

    sim = [*sim, "--no-reference"]
    out: dict[str, list[str]] = {}
    if opts.reference == "openadr":
        port = free_port()
        vtn = ["openadr-vtn", "--listen", f"127.0.0.1:{port}", "--case", opts.case.value, "--days", str(opts.days),
               "--ven-name", opts.site, "--reports-out", str(opts.out / "logs" / "openadr_vtn_reports.json")]
        for flag in ("--config", "--seed", "--evs", "--sessions", "--start"):
            if flag in common:
                vtn += [flag, common[common.index(flag) + 1]]
        out["openadr_vtn"] = _cmd(*vtn)
        out["openadr_ven"] = _cmd("openadr-ven", "--vtn-url", f"http://127.0.0.1:{port}/OpenADR2/Simple/2.0b",
                                  "--ven-name", opts.site, "--sim-clock",
                                  "--stats", str(opts.out / "logs" / "openadr_ven_stats.json"), *common)
        sim += ["--wait-for", "aggregator,pv_feed,openadr_ven"]
    else:
        agg = [*agg, "--reference", opts.reference]
    out |= {"aggregator": _cmd(*agg), "pv_feed": commands["pv_feed"], "charger_sim": _cmd(*sim)}
    return {**out, **{k: v for k, v in commands.items() if k not in out}}


def _with_ocpp(commands: dict[str, list[str]], opts: UpOptions, endpoints: list[str],
               sim: list[str]) -> dict[str, list[str]]:
    """`--stations ocpp|ocpp16`: an OCPP gateway in lockstep before the simulator, whose stations then speak OCPP
    (2.0.1 or 1.6J) to it."""
    import json

    from common.wire.bus import free_port

    ws = f"ws://127.0.0.1:{free_port()}"
    gw_config = opts.out / "logs" / "ocpp_gateway.json"  # logs/: the run's result files stay those of `simulate`
    gw_config.parent.mkdir(parents=True, exist_ok=True)
    # The simulated station ids are not listed: any id is let in (a loopback demo, security profile 0). A replay's
    # EVs are its stations' stays and its id tokens its drivers (`ocpp_station.id_token`): the gateway names the
    # EVs by their EVSE, so that a driver seen at two stations stays two of the simulator's EVs.
    replay = opts.replay or opts.sessions is not None
    gw = {"gateway_id": "ocpp", "allow_unknown": True} | ({"ev_id": "evse"} if replay else {})
    gw_config.write_text(json.dumps(gw) + "\n", encoding="utf-8")
    gateway = _cmd("ocpp-gateway", "--listen", ws, "--lockstep", "--config", str(gw_config), "--site", opts.site,
                   *[a for e in endpoints for a in ("--connect", e)],
                   "--stats", str(opts.out / "logs" / "ocpp_gateway_stats.json"))
    sim = [*sim, "--protocol", opts.stations, "--gateway", ws]
    for flag, n in zip(("--a-only", "--not-following", "--not-drawing"), opts.misfits, strict=True):
        if n:
            sim += [flag, str(n)]
    if "--batch" in sim:
        sim.remove("--batch")  # the gateway batches
    out = {k: v for k, v in commands.items() if k != "charger_sim"}
    out["ocpp_gateway"] = gateway
    out["charger_sim"] = _cmd(*sim)
    return out


def _local_env() -> dict[str, str]:
    """The children's environment without a deployment's bus credentials: `up`'s router is an open one
    on loopback, and a client presenting a user or certificate cannot join it (docs/security.md)."""
    return {k: v for k, v in os.environ.items() if k not in BUS_ENV}


def _tail(path: Path, lines: int = 3) -> str:
    try:
        text = path.read_text(encoding="utf-8", errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(text[-lines:])


def _stop(procs: dict[str, subprocess.Popen]) -> None:
    # Reverse start order: the router goes last so that the others can still close cleanly. A second
    # signal meanwhile would leave children unwaited; the stop is bounded anyway (GRACE_S, then SIGKILL).
    with signals_held():
        for p in reversed(list(procs.values())):
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + GRACE_S
        for p in reversed(list(procs.values())):
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


class TickWatch:
    """How far the simulator is, from its ticks on the run's router: `steps` simulation steps done.

    For `up`'s progress bar, so it is cosmetic: it joins the bus from a thread of its own (a client
    session, retrying until the router is up) and a failure there only leaves `steps` where it
    was; it never fails or delays the run. `stop()` closes the session (an open one would hang
    the process at exit).
    """

    def __init__(self, site: str, port: int, attempt_ms: int = 1000) -> None:
        from common.wire.bus import BusConfig

        self.bus = BusConfig(site=site, connect=(local_endpoint(port),), connect_timeout_ms=attempt_ms)
        self.steps = 0
        self.connected = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tick-watch", daemon=True)

    def start(self) -> TickWatch:
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        self._thread.join(timeout_s)

    def _on_tick(self, sample: object) -> None:
        from common.wire.messages import Tick, decode

        # Tick k goes out when steps 0…k-1 are done; the closing tick has k = days × steps per day.
        with contextlib.suppress(Exception):  # garbage on the key is not our business here
            self.steps = max(self.steps, decode(sample.payload.to_bytes(), Tick).step)  # type: ignore[attr-defined]

    def _run(self) -> None:
        from common.wire.bus import Keys, open_session

        while not self._stop.is_set():
            try:
                with open_session(self.bus) as session:
                    sub = session.declare_subscriber(Keys(self.bus.site).clock, self._on_tick)
                    self.connected.set()
                    try:
                        self._stop.wait()
                    finally:
                        sub.undeclare()
                return
            except Exception:  # the router is not up yet, or went away: try again
                self._stop.wait(0.2)


def run_services(opts: UpOptions, on_poll: Callable[[], None] | None = None) -> None:
    """Start everything, wait for the three services to finish, stop the router. Raises ServiceError.

    `on_poll()` is called every 50 ms while the services run (`up` updates its progress bar)."""
    from common.wire.bus import free_port

    port = opts.port or free_port()
    logs = opts.out / "logs"
    from common.sim.sessions_files import SESSIONS_CSV, SESSIONS_JSON, attach_sessions_file

    for name in (SESSIONS_CSV, SESSIONS_JSON):  # a previous run's real-driver figures are not this run's
        (opts.out / name).unlink(missing_ok=True)
    run_processes({name: (cmd, logs / f"{name}.log") for name, cmd in service_commands(opts, port).items()},
                  routers=set(LONG_RUNNING), timeout_s=opts.timeout_s, on_poll=on_poll)
    attach_sessions_file(opts.out)  # a sessions replay: its figures into the summary, as `simulate`'s


def run_processes(commands: dict[str, tuple[list[str], Path]], routers: set[str], timeout_s: float | None = None,
                  on_poll: Callable[[], None] | None = None,
                  on_start: Callable[[dict[str, subprocess.Popen]], None] | None = None,
                  router_loss_fatal: bool = True) -> None:
    """Start `commands` (name → (argv, log file)) in order, wait until every one not in `routers` has exited 0,
    then stop them all (routers last). A child that fails raises ServiceError, and so does a router that exits
    unless `router_loss_fatal` is off (a mesh: its sites fail over or wait for the router to return).

    `on_start(procs)` is called once all are started (a test's hook: it may kill one); `on_poll()` every 50 ms."""
    procs: dict[str, subprocess.Popen] = {}
    files = []
    try:
        for name, (cmd, path) in commands.items():
            path.parent.mkdir(parents=True, exist_ok=True)
            log = path.open("w", encoding="utf-8")
            files.append(log)
            procs[name] = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                           start_new_session=True, env=child_env(_local_env()))
        if on_start is not None:
            on_start(procs)
        started = time.monotonic()
        services = [n for n in procs if n not in routers]
        while True:
            for name, p in procs.items():
                code = p.poll()
                if code is None or (code == 0 and name not in routers):
                    continue
                if name not in routers or router_loss_fatal:  # a mesh router gone: its sites fail over or wait
                    raise ServiceError(f"{name} exited with code {code}: {_tail(commands[name][1])}")
            if all(procs[n].poll() == 0 for n in services):
                break
            if timeout_s is not None and time.monotonic() - started > timeout_s:
                raise ServiceError(f"the run did not finish in {timeout_s:g} s")
            if on_poll is not None:
                on_poll()
            time.sleep(0.05)
    finally:
        _stop(procs)
        for f in files:
            f.close()
