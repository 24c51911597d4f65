"""The `evfleet` commands that run the services on the bus; registered onto the main app.

`evfleet up` is the embedded default: a router and the three services as separate processes on
loopback, in lockstep. The per-service commands are what `docker-compose.yml` runs.
"""

import contextlib
from pathlib import Path
from typing import Annotated

import typer

from services.cli.helpers import (
    ConfigOpt,
    DriversOpt,
    SessionsOpt,
    StartOpt,
    UserError,
    check_out_dir,
    load_cli_config,
    note_sessions,
    out,
    print_day_table,
    print_drivers_table,
    progress,
    replay_days,
    resolve_drivers,
)
from services.cli.site import ClockOriginOpt, ClockSpeedOpt, open_site, remove_history, site_clock, site_db


def _policy_help() -> str:
    from common.control.registry import policy_names

    return f"A policy by name: {', '.join(policy_names())} (fqi from --model)."


PolicyOpt = Annotated[str | None, typer.Option(help=_policy_help())]
SiteOpt = Annotated[str, typer.Option("--site", envvar="EVFLEET_SITE", help="Deployment name in every key.")]
ConnectOpt = Annotated[
    list[str] | None,
    typer.Option("--connect", envvar="EVFLEET_CONNECT",
                 help="Zenoh endpoint to connect to (repeatable); default tcp/127.0.0.1:7447."),
]
ModeOpt = Annotated[str, typer.Option("--mode", envvar="EVFLEET_MODE", help="Zenoh mode: client or peer.")]
SeedOpt = Annotated[int | None, typer.Option(help="Seed of every random stream (default: the config's).")]
EvsOpt = Annotated[int | None, typer.Option(help="Fleet size (default: the config's, 100).")]
LearnOpt = Annotated[bool, typer.Option("--learn", help="Record every transition (SQLite) and refit Q at the end of "
                                        "each day: day 0 random, then ε-greedy on the last refit (Algorithm 1).")]
TreesOpt = Annotated[int, typer.Option(min=1, max=1000, help="--learn: trees in the ensemble.")]
IterOpt = Annotated[int, typer.Option(min=1, max=1000, help="--learn: K, Q-iterations per refit.")]
GammaOpt = Annotated[float, typer.Option(min=0, max=0.999999, help="--learn: discount factor.")]
RegressorOpt = Annotated[str, typer.Option(help="--learn: extra_trees or random_forest.")]
PROTOCOLS = ("zenoh", "ocpp", "ocpp16")  # charger-sim --protocol
STATIONS = ("sim", "ocpp", "ocpp16")  # up --stations
AOnlyOpt = Annotated[int, typer.Option(min=0, help="OCPP 1.6 stations: the stations of the first N EVs take only A "
                                       "(ChargingScheduleAllowedChargingRateUnit = Current).")]
NotFollowingOpt = Annotated[int, typer.Option(min=0, help="OCPP stations: the stations of the last N EVs ignore "
                                              "every limit (charge at full power), for the closed loop.")]
NotDrawingOpt = Annotated[int, typer.Option(min=0, help="OCPP stations: the N EVs before those stop taking power at "
                                            "80 % SOC (SuspendedEV), for the closed loop.")]


def _learning(cfg, case, policy, model, out_dir, store, model_out, run, sync, regressor, trees, iterations, gamma):
    """`--learn`: the store, trainer and refitter (services.aggregator.learn), or a one-line UserError."""
    from common.learn.fqi import REGRESSORS, FittedQIteration
    from services.aggregator.history import SITE_DB
    from services.aggregator.learn import Learning, StoreError

    if model is not None or policy not in (None, "random", "fqi"):
        raise UserError("--learn acts with the learner (day 0 random, then FQI): give no --model, "
                        "and --policy random or none")
    if regressor not in REGRESSORS:
        raise UserError(f"--regressor: choose one of {', '.join(REGRESSORS)}")
    if store is None and out_dir is None:
        raise UserError("--learn needs --out DIR or --store FILE")
    store = store or out_dir / SITE_DB
    model_out = model_out or (out_dir or store.parent) / "model.npz"
    learner = FittedQIteration(regressor=regressor, n_estimators=trees, gamma=gamma, n_iterations=iterations,
                               random_state=cfg.seed)
    try:
        return Learning(cfg, case, learner, store, run, model_out, sync,
                        log=lambda m: typer.echo(f"aggregator: {m}", err=True))
    except StoreError as exc:
        raise UserError(f"--store: {exc}") from None


STOPPED_REFIT_S = 2.0  # how long a stopped learning aggregator waits for the refit under way

# Where each BusConfig field comes from, for one-line errors: options, or (credentials) the
# environment — secrets never go on the command line, where `ps` shows them to every user.
_BUS_SOURCES = {"site": "--site", "mode": "--mode", "connect": "--connect", "listen": "--listen",
                "username": "EVFLEET_USER", "password": "EVFLEET_PASSWORD", "tls_root_ca": "EVFLEET_TLS_CA",
                "tls_cert": "EVFLEET_TLS_CERT", "tls_key": "EVFLEET_TLS_KEY", "zenoh_config_file": "--zenoh-config"}


def _bus_error(exc) -> str:
    """The first error of a BusConfig ValidationError as one line, named by where the value came from."""
    from common.model.validation import first_error

    where, msg = first_error(exc)
    field = where.split(".", 1)[0]
    return f"{_BUS_SOURCES.get(field, field)}: {msg}" if where else msg


def _bus_credentials() -> dict:
    """BusConfig's credential fields from the environment (docs/security.md); unset ones are left out."""
    import os


    env = {k: os.environ.get(k, "").strip() for k in (
        "EVFLEET_USER", "EVFLEET_PASSWORD", "EVFLEET_PASSWORD_FILE", "EVFLEET_TLS_CA", "EVFLEET_TLS_CERT",
        "EVFLEET_TLS_KEY")}
    password = os.environ.get("EVFLEET_PASSWORD") or None  # taken verbatim: a password may hold spaces
    if password is not None and env["EVFLEET_PASSWORD_FILE"]:
        raise UserError("set one of EVFLEET_PASSWORD or EVFLEET_PASSWORD_FILE, not both")
    if env["EVFLEET_PASSWORD_FILE"]:
        path = Path(env["EVFLEET_PASSWORD_FILE"])
        try:
            # One line: a trailing newline (echo > file, docker secrets) is not part of the password.
            password = path.read_text(encoding="utf-8").rstrip("\r\n")
        except (OSError, UnicodeDecodeError) as exc:
            raise UserError(f"EVFLEET_PASSWORD_FILE: cannot read {path}: {exc.strerror or exc}") from None
        if not password:
            raise UserError(f"EVFLEET_PASSWORD_FILE: {path} is empty")
    fields = {"username": env["EVFLEET_USER"] or None, "password": password,
              "tls_root_ca": env["EVFLEET_TLS_CA"] or None, "tls_cert": env["EVFLEET_TLS_CERT"] or None,
              "tls_key": env["EVFLEET_TLS_KEY"] or None}
    return {k: v for k, v in fields.items() if v is not None}


def _bus(site: str, connect: list[str] | None, mode: str = "client"):
    """The service's BusConfig from its options and the EVFLEET_USER / _PASSWORD[_FILE] / _TLS_* environment."""
    from pydantic import ValidationError

    from common.wire.bus import DEFAULT_PORT, BusConfig

    eps: list[str] = []
    for c in connect or [f"tcp/127.0.0.1:{DEFAULT_PORT}"]:
        eps += [e.strip() for e in c.split(",") if e.strip()]  # the env var may hold a list
    try:
        bus = BusConfig(site=site, mode=mode, connect=tuple(eps), **_bus_credentials())
    except ValidationError as exc:
        raise UserError(_bus_error(exc)) from None
    try:
        bus.zenoh_config()  # a value zenoh refuses fails here, before the service starts
    except ValueError as exc:
        raise UserError(str(exc)) from None
    return bus


def _policy(policy: str | None, model: Path | None, config, case):
    """A baseline by name, or a trained model (through the policy registry); one-line errors."""
    from common.control.registry import resolve_policy
    from common.model.config import ConfigError

    if (policy is None) == (model is None):
        raise UserError("give exactly one of --policy NAME or --model PATH")
    try:
        return resolve_policy(policy, config, case, model)
    except ConfigError as exc:  # a model file that cannot be used: its message names the file
        raise UserError(f"--model: {exc}") from None
    except ValueError as exc:
        raise UserError(f"--policy: {exc}") from None


def _drivers_for(option: str | None, policy: object, config, model: Path | None):
    """The driver model a service plans with: `--drivers`, else the one a model that reads it needs (the
    drivers.npz beside it; a sessions replay fits its own), else none: baselines plan with declared departures."""
    from services.cli.offline import model_reads_drivers

    reads = model_reads_drivers(policy)
    return resolve_drivers(option if option is not None or reads else "none", config, model, needed=reads,
                           targets=("stay_h",))  # control reads the stays alone


def _service_policy(policy: str | None, model: Path | None, config, case):
    """The aggregator service's policy and its start-up flags: a model it cannot use (missing, corrupt,
    for another case) is not a crash but the greedy fallback, said in the log and in every telemetry."""

    if model is None or policy is not None:  # a request to fix, not a file: refused as always
        return _policy(policy, model, config, case), {}
    try:
        return _policy(None, model, config, case), {}
    except UserError as exc:
        from common.control.registry import make_policy

        typer.echo(f"aggregator: {exc}; acting with the greedy fallback", err=True)
        return make_policy("greedy"), {"policy": f"greedy fallback: {exc}"}


def _write_stats(path: Path | None, stats: dict) -> None:
    if path is not None:
        import json

        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(stats, indent=2, sort_keys=True) + "\n", encoding="utf-8")


def _service_errors(fn):
    """Run a service body; a lost peer is one line and exit 1, Ctrl-C (SIGTERM, SIGHUP) is 130."""
    from common.wire.bus import BusTimeoutError
    from services.stopping import stop_on_signals

    stop_on_signals()  # docker stop, `evfleet up` stopping us: sessions close in `finally`
    try:
        return fn()
    except BusTimeoutError as exc:
        typer.echo(f"evfleet: error: {exc}", err=True)
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        raise typer.Exit(130) from None


def _up_mesh(cfg, n_sites, n_routers, sites_file, stations, port, learn, base) -> None:
    """`evfleet up --sites N [--routers M] [--sites-file F]`: a router mesh and its sites (services.mesh)."""
    from common.model.config import ConfigError
    from common.sim.results import read_summary
    from common.wire.bus import free_port
    from services.mesh import load_sites_file, plan_mesh
    from services.runner import ServiceError, WatchHint

    if stations != "sim":
        raise UserError("--sites: the mesh runs the simulated stations (--stations sim)")
    try:
        spec = load_sites_file(sites_file) if sites_file is not None else None
        m = n_routers or (spec.routers if spec is not None and spec.routers else 1)
        ports = [port or free_port(), *[free_port() for _ in range(m - 1)]]
        if len(set(ports)) != m:
            raise ConfigError("--port: choose another, a free port the mesh picked is the same")
        if learn:
            if base.model is not None or base.policy not in (None, "random", "fqi"):
                raise UserError("--learn acts with the learner (day 0 random, then FQI): give no --model, "
                                "and --policy random or none")
            base.policy = "random"
        mesh = plan_mesh(base, cfg, n_sites, spec, ports)
    except ConfigError as exc:
        raise UserError(f"--sites-file: {exc}" if sites_file is not None else str(exc)) from None
    for site in mesh.sites:  # fail fast, before any process starts
        from services.aggregator.history import SITE_DB

        if site.opts.learn is not None and (site.opts.out / SITE_DB).exists():
            raise UserError(f"--out: {site.opts.out / SITE_DB} holds an earlier run; remove it or "
                            "choose another --out")
        if site.opts.learn is None:
            try:
                _policy(site.opts.policy, site.opts.model, site.config, site.opts.case)
            except UserError as exc:
                raise UserError(f"site {site.name!r}: {exc}") from None
            remove_history(site.opts.out)  # a run from day 0 again, as `up` of one site
    hint = WatchHint("'*'", mesh.ports[0], lambda line: typer.echo(line, err=True))
    try:
        mesh.run(on_poll=hint.poll)
    except ServiceError as exc:
        typer.echo(f"evfleet: error: {exc}", err=True)
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        typer.echo("evfleet: interrupted; services stopped", err=True)
        raise typer.Exit(130) from None
    for site in mesh.sites:
        out.print(f"site {site.name} (router {site.routers[0]}{', failover' if len(site.routers) > 1 else ''}):")
        print_day_table(read_summary(site.opts.out / "summary.json"))
    out.print(f"wrote {len(mesh.sites)} sites' summary.json and trace.csv under {base.out}/<site>/ (logs in "
              f"{base.out}/<site>/logs, the routers' in {base.out}/logs)")


def _up_reference(opts, reference: str, cfg) -> None:
    """`up --reference FILE|openadr`: checked before any process starts (one-line errors)."""
    from common.model.config import Case
    from services.reference_feed.curve import load_curve

    if opts.case is Case.pv:
        raise UserError("--reference: the pv case follows PV, not a purchased curve")
    if reference != "openadr":
        path = Path(reference)
        load_curve(path, cfg.time.calendar().zone)  # ConfigError: one line naming the file
        reference = str(path.resolve())
    opts.reference = reference


def register(app: typer.Typer) -> None:
    """Add the service commands to `app`."""
    from common.model.config import Case

    @app.command()
    def schema(out_dir: Annotated[Path, typer.Option("--out", help="Directory for <message>.schema.json.")] = Path(
        "out/schema")) -> None:
        """Write the JSON Schema of every bus message (the contract a gateway codes against)."""
        from common.wire.schema import write_schemas

        check_out_dir(out_dir)
        for p in write_schemas(out_dir):
            typer.echo(str(p))

    @app.command()
    def router(
        listen: Annotated[list[str] | None, typer.Option(envvar="EVFLEET_LISTEN",
                                                         help="Endpoint to listen on (repeatable; default "
                                                         "tcp/0.0.0.0:7447, or the --zenoh-config file's).")] = None,
        zenoh_config: Annotated[Path | None, typer.Option(
            "--zenoh-config", envvar="EVFLEET_ZENOH_CONFIG",
            help="A zenoh JSON5 config to start from, e.g. the router.json5 of `evfleet secure-profile` "
                 "(user/password, access control, TLS); --listen, if given, replaces its endpoints.")] = None,
        connect: Annotated[list[str] | None, typer.Option(
            "--connect", help="Another router of the mesh to connect to (repeatable; it waits for the first "
                              "link and keeps reconnecting to each); default none, or the --zenoh-config file's.")]
        = None,
        config: ConfigOpt = None,
    ) -> None:
        """Run a Zenoh router in Python (no separate binary) until Ctrl-C or SIGTERM."""
        import json
        import threading

        from pydantic import ValidationError

        from common.wire.bus import DEFAULT_PORT, WAKE_S, BusConfig, open_session

        load_cli_config(config)
        # With a config file and no --listen, the file's endpoints stand (a secure profile listens on tls/).
        eps = tuple(listen or ([] if zenoh_config is not None else [f"tcp/0.0.0.0:{DEFAULT_PORT}"]))
        try:
            bus = BusConfig(mode="router", connect=tuple(connect or ()), listen=eps, zenoh_config_file=zenoh_config)
        except ValidationError as exc:
            raise UserError(_bus_error(exc)) from None
        try:
            conf = bus.zenoh_config()
        except ValueError as exc:
            raise UserError(f"--zenoh-config: {exc}" if zenoh_config is not None else f"--listen: {exc}") from None
        file_eps = json.loads(conf.get_json("listen/endpoints"))  # a list, or a list per mode
        shown = ", ".join(eps) or (", ".join(file_eps) if isinstance(file_eps, list) else json.dumps(file_eps))
        acl = json.loads(conf.get_json("access_control/enabled"))
        users = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) is not None

        def body() -> None:
            with open_session(bus):
                meshed = f", meshed with {', '.join(connect)}" if connect else ""
                typer.echo(f"evfleet router listening on {shown}{meshed} (access control {'on' if acl else 'off'}, "
                           f"user/password {'required' if users else 'off'})", err=True)
                stop = threading.Event()
                while not stop.wait(WAKE_S):  # never an untimed wait (common.wire.bus)
                    pass

        _service_errors(body)

    @app.command("charger-sim")
    def charger_sim(
        days: Annotated[int, typer.Option(min=1, help="Days to simulate.")] = 1,
        speed: Annotated[float, typer.Option(min=0, help="0: lockstep, as fast as possible; X: X× real time.")] = 0.0,
        batch: Annotated[bool, typer.Option(help="One batched status message per step (large fleets).")] = False,
        wait_for: Annotated[str, typer.Option(help="Services to wait for before step 0.")] = "aggregator,pv_feed",
        ack_timeout: Annotated[float, typer.Option(min=0.1, help="Seconds to wait for each step's ack (a lockstep "
                                                   "refit holds the ack of a day's first step).")] = 60.0,
        start_timeout: Annotated[float, typer.Option(min=0.1, help="Seconds to wait for the --wait-for services "
                                                     "at the start.")] = 60.0,
        absent_step: Annotated[float, typer.Option(min=0, help="Least wall seconds per step while no aggregator is "
                                                   "up (the stations run on the fail-safe meanwhile).")] = 0.0,
        stats_out: Annotated[Path | None, typer.Option("--stats", help="Write the run's counters here (JSON).")] = None,
        case: Annotated[Case | None, typer.Option(help="The case whose purchased curve the simulated site publishes "
                                                  "on the reference key (load, ramp; pv: none). Default: the "
                                                  "config's.")] = None,
        protocol: Annotated[str, typer.Option(help="zenoh: statuses and commands on the bus; ocpp / ocpp16: every "
                                              "station an OCPP 2.0.1 / 1.6J charge point of `evfleet ocpp-gateway "
                                              "--lockstep`.")]
        = "zenoh",
        gateway: Annotated[str, typer.Option(help="--protocol ocpp: the gateway's ws://HOST:PORT.")]
        = "ws://127.0.0.1:9000",
        gateway_id: Annotated[str, typer.Option(help="--protocol ocpp: the gateway's bus id.")] = "ocpp",
        ocpp_exact: Annotated[bool, typer.Option(help="--protocol ocpp: add the evfleet extension (customData; 1.6: "
                                                 "DataTransfer) with the simulator's energies to the bit; off: "
                                                 "OCPP's standard fields only.")] = True,
        a_only: AOnlyOpt = 0,
        not_following: NotFollowingOpt = 0,
        not_drawing: NotDrawingOpt = 0,
        sessions_out: Annotated[Path | None, typer.Option(help="A sessions replay: write sessions.csv and "
                                                          "sessions.json (the real-driver figures) here.")] = None,
        reference: Annotated[bool, typer.Option("--reference/--no-reference", help="Publish the simulated case's "
                                                "purchased curve (off: another feed does, e.g. an openadr-ven).")]
        = True,
        live: Annotated[bool, typer.Option("--live", help="On the site's wall clock, for `aggregator --live`: no "
                                           "tick, no ack; commands applied as they come (the fail-safe when they "
                                           "lapse).")] = False,
        clock_speed: ClockSpeedOpt = 1.0,
        clock_origin: ClockOriginOpt = None,
        seed: SeedOpt = None,
        evs: EvsOpt = None,
        site: SiteOpt = "demo",
        connect: ConnectOpt = None,
        mode: ModeOpt = "client",
        sessions: SessionsOpt = None,
        start: StartOpt = None,
        config: ConfigOpt = None,
    ) -> None:
        """The simulated stations: publish every EV's status each step, apply the commands."""
        from services.charger_sim.service import SimOptions, run_charger_sim

        if protocol not in PROTOCOLS:
            raise UserError(f"--protocol: {protocol!r}: choose {', '.join(PROTOCOLS)}")
        if protocol == "zenoh" and (a_only or not_following or not_drawing):
            raise UserError("--a-only, --not-following, --not-drawing: OCPP stations only (--protocol ocpp or ocpp16)")
        cfg = load_cli_config(config, seed, case, evs, sessions, start)
        if sessions_out is not None:
            check_out_dir(sessions_out, "--sessions-out")
        ocpp = None
        if protocol != "zenoh":
            from services.charger_sim.ocpp import OcppSimOptions
            from services.ocpp_gateway.service import parse_listen

            try:
                parse_listen(gateway)
            except ValueError as exc:
                raise UserError(f"--gateway: {exc}") from None
            ocpp = OcppSimOptions(gateway_url=gateway, gateway_id=gateway_id, exact=ocpp_exact,
                                  version="1.6" if protocol == "ocpp16" else "2.0.1", a_only=a_only,
                                  not_following=not_following, not_drawing=not_drawing)
            try:
                ocpp.misfits(cfg.fleet.n_evs)
            except ValueError as exc:
                raise UserError(f"--a-only/--not-following/--not-drawing: {exc}") from None
        bus = _bus(site, connect, mode)
        if live:
            if ocpp is not None or batch or speed:
                raise UserError("--live: the simulated stations on the bus (--protocol zenoh), per-EV statuses, and "
                                "the pace of --clock-speed (no --batch, no --speed)")
            from services.charger_sim.live import LiveStationOptions, run_live_stations

            lopts = LiveStationOptions(days=days, clock=site_clock(cfg, clock_speed, clock_origin),
                                       reference_case=case if reference else Case.pv, sessions_out=sessions_out)
            stats = _service_errors(lambda: run_live_stations(cfg, bus, lopts))
            typer.echo(f"charger_sim: {stats['steps']} steps (live), {stats['statuses']} statuses out, "
                       f"{stats['deadline_misses']} deadline misses in {stats['departures']} departures", err=True)
            _write_stats(stats_out, stats)
            return
        if clock_speed != 1.0 or clock_origin is not None:
            raise UserError("--clock-speed, --clock-origin: --live only")
        opts = SimOptions(days=days, speed=speed, batch=batch, ack_timeout_s=ack_timeout, absent_step_s=absent_step,
                          start_timeout_s=start_timeout,
                          wait_for=tuple(s.strip() for s in wait_for.split(",") if s.strip()),
                          reference_case=case if reference else Case.pv, sessions_out=sessions_out)
        if ocpp is not None:
            from services.charger_sim.ocpp import run_ocpp_stations

            stats = _service_errors(lambda: run_ocpp_stations(cfg, bus, opts, ocpp))
        else:
            stats = _service_errors(lambda: run_charger_sim(cfg, bus, opts))
        typer.echo(f"charger_sim: {stats['steps']} steps ({stats['orphan_steps']} without an aggregator), "
                   f"{stats['statuses']} statuses out, {stats['commands']} commands in, "
                   f"{stats['deadline_misses']} deadline misses in {stats['departures']} departures, "
                   f"rejected {stats['rejected']}", err=True)
        _write_stats(stats_out, stats)

    @app.command("pv-feed")
    def pv_feed(
        feed_id: Annotated[str, typer.Option(help="The feed's id (key pv/<feed_id>).")] = "site",
        csv: Annotated[Path | None, typer.Option(help="CSV of timestamp (ISO or epoch s), kW; default: the model.")]
        = None,
        seed: SeedOpt = None,
        evs: EvsOpt = None,
        site: SiteOpt = "demo",
        connect: ConnectOpt = None,
        mode: ModeOpt = "client",
        sessions: SessionsOpt = None,
        start: StartOpt = None,
        config: ConfigOpt = None,
    ) -> None:
        """Publish PV every simulation step (answering the simulator's ticks)."""
        from services.pv_feed.service import PVOptions, run_pv_feed

        cfg = load_cli_config(config, seed, None, evs, sessions, start)
        bus = _bus(site, connect, mode)
        opts = PVOptions(feed_id=feed_id, csv=csv)
        from services.pv_feed.service import PVFeed

        PVFeed(cfg, opts)  # a bad CSV fails here, before joining the bus
        n = _service_errors(lambda: run_pv_feed(cfg, bus, opts))
        typer.echo(f"pv_feed: {n} samples out", err=True)

    @app.command("reference-feed")
    def reference_feed(
        file: Annotated[Path, typer.Option("--file", help="The purchased curve: CSV (time,kW; time epoch s, ISO 8601 "
                                           "or HH:MM for a daily profile) or JSON (docs/gateways.md).")],
        check: Annotated[float, typer.Option(min=0.1, help="Seconds between checks of the file for changes (then "
                                             "it is published again) and of the days ahead.")] = 60.0,
        site: SiteOpt = "demo",
        connect: ConnectOpt = None,
        mode: ModeOpt = "client",
        config: ConfigOpt = None,
    ) -> None:
        """Publish a site's purchased curve on evfleet/<site>/reference and answer its queryable."""
        from services.reference_feed.curve import load_curve
        from services.reference_feed.service import FeedOptions, run_reference_feed

        cfg = load_cli_config(config)
        load_curve(file, cfg.time.calendar().zone)  # a bad file fails here, before joining the bus
        bus = _bus(site, connect, mode)
        n = _service_errors(lambda: run_reference_feed(cfg, bus, FeedOptions(file=file, check_s=check)))
        typer.echo(f"reference_feed: {n} schedules published", err=True)

    @app.command()
    def portfolio(
        sites: Annotated[str, typer.Option(help="The sites whose references it sets, comma-separated.")],
        curve: Annotated[Path, typer.Option("--curve", help="The portfolio's purchased curve: CSV or JSON, as "
                                            "`reference-feed --file` takes.")],
        shares: Annotated[str | None, typer.Option(help="Each site's fixed share, comma-separated in --sites "
                                                   "order (relative; default equal): what it follows beyond "
                                                   "the next control step.")] = None,
        site: SiteOpt = "portfolio",
        connect: ConnectOpt = None,
        mode: ModeOpt = "client",
        config: ConfigOpt = None,
    ) -> None:
        """Split one purchased curve across the sites every control step, from their telemetry's flexibility."""
        import re

        from common.wire.bus import SITE_PATTERN
        from services.portfolio.service import PortfolioOptions, run_portfolio
        from services.reference_feed.curve import load_curve

        cfg = load_cli_config(config)
        names = [s.strip() for s in sites.split(",") if s.strip()]
        bad = [n for n in names if not re.fullmatch(SITE_PATTERN, n)]
        if not names or bad or len(set(names)) != len(names):
            raise UserError(f"--sites: {', '.join(bad) or sites!r}: distinct site names (letters, digits, _.-)")
        weights = None
        if shares is not None:
            try:
                weights = [float(x) for x in shares.split(",")]
            except ValueError:
                raise UserError(f"--shares: {shares!r}: numbers, comma-separated") from None
            if len(weights) != len(names) or any(not w >= 0 for w in weights) or sum(weights) <= 0:
                raise UserError(f"--shares: one share ≥ 0 per site ({len(names)}), not all 0")
        try:
            table = load_curve(curve, cfg.time.calendar().zone)
        except ValueError as exc:
            raise UserError(f"--curve: {exc}") from None
        bus = _bus(site, connect, mode)
        n = _service_errors(lambda: run_portfolio(cfg, bus, PortfolioOptions(sites=names, curve=table,
                                                                             shares=weights)))
        typer.echo(f"portfolio: {n} control steps split", err=True)

    @app.command()
    def aggregator(
        case: Annotated[Case, typer.Option(help="Objective: load following, ramp service or PV.")] = Case.load,
        policy: PolicyOpt = None,
        model: Annotated[Path | None, typer.Option(help="A trained model (the learner's file).")] = None,
        out_dir: Annotated[Path | None, typer.Option("--out", help="Write summary.json and trace.csv here.")] = None,
        feed_id: Annotated[str, typer.Option(help="The PV feed to follow.")] = "site",
        learn: LearnOpt = False,
        store: Annotated[Path | None, typer.Option(help="The site's SQLite file: its history (stays, signals, "
                                                   "steps) and, --learn, its transitions, models and gate "
                                                   "decisions (default OUT/site.sqlite; none without --out).")]
        = None,
        model_out: Annotated[Path | None, typer.Option(help="--learn: where each refit's model is saved "
                                                       "(default OUT/model.npz).")] = None,
        run: Annotated[str | None, typer.Option(help="--learn: the run's key in the store (default: the site).")]
        = None,
        sync_refit: Annotated[bool, typer.Option(help="--learn: the decision after a day's end waits for its refit "
                                                 "(lockstep, reproducible); off: control never waits.")] = True,
        regressor: RegressorOpt = "extra_trees",
        trees: TreesOpt = 50,
        iterations: IterOpt = 25,
        gamma: GammaOpt = 0.95,
        live: Annotated[bool, typer.Option("--live", help="Wall clock, real stations: act every control step of "
                                           "wall time on the latest status of every EV (no simulator tick).")]
        = False,
        period: Annotated[float | None, typer.Option(min=0.01, help="--live: control period in seconds (default: "
                                                     "the config's control step).")] = None,
        presence_grace: Annotated[float, typer.Option(min=0, help="--live: seconds a station's liveliness token may "
                                                      "be gone before its EVs count as unavailable.")] = 30.0,
        settle: Annotated[float, typer.Option(min=0, max=60, help="--live: wall seconds a control step on the grid "
                                              "waits for the statuses of its instant (stations metering on the same "
                                              "grid publish just after it), then decides as of that instant.")]
        = 0.0,
        reference: Annotated[Path | None, typer.Option("--reference", help="The purchased curve from a file (CSV or "
                                                       "JSON, as `reference-feed --file`), besides any on the bus.")]
        = None,
        explore: Annotated[float, typer.Option(min=0, max=1, help="--live --learn: the chance a control step "
                                               "explores, within the learner's window around the incumbent's "
                                               "action (critical EVs always charge); 0: never.")] = 0.1,
        gate_days: Annotated[int, typer.Option(min=1, max=366, help="--live --learn: the site's last recorded days "
                                               "the gate replays a candidate on.")] = 3,
        clock_speed: ClockSpeedOpt = 1.0,
        clock_origin: ClockOriginOpt = None,
        bad_night: Annotated[list[int] | None, typer.Option(hidden=True, help="A drill: fit night N's candidate "
                                                            "on shuffled rewards (the gate must refuse it).")] = None,
        seed: SeedOpt = None,
        evs: EvsOpt = None,
        site: SiteOpt = "demo",
        connect: ConnectOpt = None,
        mode: ModeOpt = "client",
        sessions: SessionsOpt = None,
        start: StartOpt = None,
        drivers: DriversOpt = None,
        config: ConfigOpt = None,
    ) -> None:
        """Keep the fleet view from statuses, act with a policy, command every plugged EV."""
        from services.aggregator.service import AggregatorOptions, run_aggregator, write_results
        from services.reference_feed.curve import load_curve

        if out_dir is not None:  # it writes there at the end of the run: refused now, not then
            check_out_dir(out_dir)
        cfg = load_cli_config(config, seed, case, evs, sessions, start)
        bus = _bus(site, connect, mode)
        curve = load_curve(reference, cfg.time.calendar().zone) if reference is not None else None
        if curve is not None and case is Case.pv:
            raise UserError("--reference: the pv case follows PV, not a purchased curve")
        db = site_db(store, out_dir)
        if live:
            from services.aggregator.live import LiveOptions, run_live

            clock = site_clock(cfg, clock_speed, clock_origin)
            history = None
            if learn:
                if model is not None or policy not in (None, "greedy", "fqi"):
                    raise UserError("--live --learn drives with the models its gate promotes (greedy until then): "
                                    "give no --model or --policy")
                if db is None:
                    raise UserError("--live --learn needs --out DIR or --store FILE (the site's history)")
                history = open_site(db, site, cfg, case, {
                    "regressor": regressor, "trees": trees, "iterations": iterations, "gamma": gamma,
                    "explore": explore, "gate_days": gate_days, "bad_nights": bad_night or (),
                    "drivers": _drivers_for(drivers, None, cfg, None) if drivers is not None else None})
                pol, flags, planned = history.policy, {}, history.start_drivers
            else:
                # A real site: the purchased curve comes from the bus or --reference, never from the simulated fleet.
                pol, flags = _service_policy(policy, model, cfg, case)
                planned = _drivers_for(drivers, pol, cfg, model)
                history = open_site(db, site, cfg, case) if db is not None else None
            opts = LiveOptions(feed_id=feed_id, period_s=period, presence_grace_s=presence_grace, flags=flags,
                               reference=curve, drivers=planned, clock_speed=clock.speed, settle_s=settle,
                               core_hook=None if history is None else history.attach,
                               on_control=None if history is None else history.on_step)
            try:
                n = _service_errors(lambda: run_live(cfg, bus, case, pol, opts, now=clock.now))
            finally:
                if history is not None:
                    history.close()
            typer.echo(f"aggregator: {n} control steps (live)", err=True)
            return
        if clock_speed != 1.0 or clock_origin is not None:
            raise UserError("--clock-speed, --clock-origin: --live only (in lockstep the simulator's ticks are the "
                            "clock)")
        learning = None
        if learn:
            learning = _learning(cfg, case, policy, model, out_dir, db, model_out, run or site, sync_refit,
                                 regressor, trees, iterations, gamma)
            pol = learning.policy
            flags = {}
        else:
            pol, flags = _service_policy(policy, model, cfg, case)
        history = open_site(db, site, cfg, case) if db is not None else None
        from common.sim.simulator import simulated_daily_kwh

        # Sim mode: the summary names the simulated fleet's expected energy, a figure of the simulator's side; the
        # purchased curve itself comes from the bus (the simulator publishes it) or --reference.
        agg_opts = AggregatorOptions(feed_id=feed_id, flags=flags, expected_daily_kwh=simulated_daily_kwh(cfg),
                                     reference=curve, drivers=_drivers_for(drivers, pol, cfg, model))
        def attach(core) -> None:
            for part in (learning, history):
                if part is not None:
                    part.attach(core)

        finished = False
        try:
            result = _service_errors(lambda: run_aggregator(
                cfg, bus, case, pol, agg_opts, core_hook=attach,
                on_tick=None if history is None else history.on_tick))
            finished = True
        finally:
            if learning is not None:
                # Stopped: a refit under way is not waited for long (its transitions are stored: the next run
                # refits them); it runs in a daemon thread, which dies with the process.
                learning.close(None if finished else STOPPED_REFIT_S)
            if history is not None:
                history.close()
        if learning is not None:
            typer.echo(f"aggregator: {learning.recorded} transitions recorded ({learning.replayed} already stored) "
                       f"in {learning.store.path}; model {learning.refitter.model_path}", err=True)
        if out_dir is not None:
            write_results(result, cfg, out_dir)
        for d in result.days:
            typer.echo(f"aggregator: day {d.day} reward {d.reward:.6g} misses {d.deadline_misses}", err=True)

    @app.command()
    def up(
        case: Annotated[Case, typer.Option(help="Objective: load following, ramp service or PV.")] = Case.load,
        policy: PolicyOpt = None,
        model: Annotated[Path | None, typer.Option(help="A trained model (the learner's file).")] = None,
        days: Annotated[int | None, typer.Option(min=1, max=3650, help="Days to simulate (default 1; a sessions "
                                                 "replay: the file's days from --start).")] = None,
        speed: Annotated[float, typer.Option(min=0, help="0: lockstep, as fast as possible; X: X× real time.")] = 0.0,
        out_dir: Annotated[Path, typer.Option("--out", help="Directory for summary.json, trace.csv, logs.")] = Path(
            "out/up"),
        seed: SeedOpt = None,
        evs: EvsOpt = None,
        batch: Annotated[bool, typer.Option(help="Batched statuses and commands (large fleets).")] = False,
        stations: Annotated[str, typer.Option(help="sim: the simulated stations on the bus; ocpp / ocpp16: the same "
                                              "stations as OCPP 2.0.1 / 1.6J charge points of an `evfleet "
                                              "ocpp-gateway`.")] = "sim",
        a_only: AOnlyOpt = 0,
        not_following: NotFollowingOpt = 0,
        not_drawing: NotDrawingOpt = 0,
        port: Annotated[int | None, typer.Option(help="Router port on 127.0.0.1 (default: a free one).")] = None,
        learn: LearnOpt = False,
        regressor: RegressorOpt = "extra_trees",
        trees: TreesOpt = 50,
        iterations: IterOpt = 25,
        gamma: GammaOpt = 0.95,
        sites: Annotated[int | None, typer.Option(min=1, max=100, help="A mesh: N sites, each its own stations, "
                                                  "PV feed, reference and aggregator under evfleet/<site>/ "
                                                  "(site-0 … with seeds seed+i, or the --sites-file's), files in "
                                                  "OUT/<site>/.")] = None,
        routers: Annotated[int | None, typer.Option(min=1, max=16, help="--sites: routers in the mesh (default "
                                                    "the sites file's, or 1); site i lives on router i mod M.")]
        = None,
        sites_file: Annotated[Path | None, typer.Option("--sites-file", help="--sites: a TOML or JSON file listing "
                                                        "the sites (name, case, policy, evs, seed, settings, router, "
                                                        "failover; docs/services.md).")] = None,
        reference: Annotated[str, typer.Option("--reference", help="The purchased curve: sim (the simulator "
                                               "publishes the case's), a curve FILE (the aggregator's --reference), "
                                               "or openadr (a lab VTN sends the case's curve to an openadr-ven; "
                                               "docs/openadr.md).")] = "sim",
        sessions: SessionsOpt = None,
        start: StartOpt = None,
        drivers: DriversOpt = None,
        config: ConfigOpt = None,
    ) -> None:
        """Start a router and the three services as processes, run in lockstep, stop them all."""
        from common.wire.bus import free_port
        from services.runner import ServiceError, TickWatch, UpOptions, WatchHint, run_services
        from services.stopping import stop_on_signals

        stop_on_signals()  # SIGTERM, SIGHUP: stop the children as Ctrl-C does
        check_out_dir(out_dir)
        if stations not in STATIONS:
            raise UserError(f"--stations: {stations!r}: choose {', '.join(STATIONS)}")
        misfits = (a_only, not_following, not_drawing)
        if stations == "sim" and any(misfits):
            raise UserError("--a-only, --not-following, --not-drawing: OCPP stations only (--stations ocpp or ocpp16)")
        cfg = load_cli_config(config, seed, case, evs, sessions, start)
        if any(misfits):
            from services.charger_sim.ocpp import OcppSimOptions

            try:
                OcppSimOptions(version="1.6" if stations == "ocpp16" else "2.0.1", a_only=a_only,
                               not_following=not_following, not_drawing=not_drawing).misfits(cfg.fleet.n_evs)
            except ValueError as exc:
                raise UserError(f"--a-only/--not-following/--not-drawing: {exc}") from None
        if sites is not None or sites_file is not None or routers is not None:
            if sessions is not None:
                raise UserError("--sessions: a mesh (--sites) replays no sessions file; run the site on its own")
            _up_mesh(cfg, sites, routers, sites_file, stations, port, learn, UpOptions(
                case=case, policy=policy, model=model, days=days, speed=speed, out=out_dir, seed=seed, evs=evs,
                batch=batch, config=config, learn=(regressor, trees, iterations, gamma) if learn else None))
            return
        note_sessions(cfg)
        days = replay_days(cfg, days, 1)
        if learn:
            from common.learn.fqi import REGRESSORS

            if model is not None or policy not in (None, "random", "fqi"):
                raise UserError("--learn acts with the learner (day 0 random, then FQI): give no --model, "
                                "and --policy random or none")
            if regressor not in REGRESSORS:
                raise UserError(f"--regressor: choose one of {', '.join(REGRESSORS)}")
            from services.aggregator.history import SITE_DB

            if (out_dir / SITE_DB).exists():  # `up` starts at day 0: an old store would swallow it
                raise UserError(f"--out: {out_dir / SITE_DB} holds an earlier run; remove it or "
                                "choose another --out")
            policy = "random"
        else:
            remove_history(out_dir)  # a run from day 0 again: its history is its own, as its summary.json is
            # Fail fast, before any process starts: the policy, and the driver model it plans with (fitted here
            # once and handed to the aggregator as a file, so that it starts at once).
            fitted = _drivers_for(drivers, _policy(policy, model, cfg, case), cfg, model)
            if fitted is not None and (drivers is None or drivers == "fit"):
                drivers = str(fitted.save(out_dir / "drivers.npz"))
        learner = (regressor, trees, iterations, gamma) if learn else None
        opts = UpOptions(case=case, policy=policy, model=model, days=days, speed=speed, out=out_dir, seed=seed,
                         evs=evs, batch=batch, port=port or free_port(), config=config, learn=learner,
                         sessions=sessions, start=start.date() if start is not None else None, drivers=drivers)
        opts.stations = stations
        opts.misfits = misfits
        if reference != "sim":
            _up_reference(opts, reference, cfg)
        # The router's port is random unless --port: say how to watch this very run, once it is worth it.
        hint = WatchHint(opts.site, opts.port, lambda line: typer.echo(line, err=True))
        total = cfg.time.calendar().day_start_step(days)
        with progress() as bar:
            task = bar.add_task(f"{opts.case.value} over the bus: simulated steps", total=total)
            # The bar follows the simulator's ticks on the run's own router; only when it is shown.
            watch = None if bar.disable else TickWatch(opts.site, opts.port).start()

            def on_poll() -> None:
                hint.poll()
                if watch is not None:
                    with contextlib.suppress(Exception):  # cosmetic: never fails the run
                        bar.update(task, completed=watch.steps)

            try:
                run_services(opts, on_poll=on_poll)
            except ServiceError as exc:  # a failure of the run, not of the request: exit 1
                typer.echo(f"evfleet: error: {exc}", err=True)
                raise typer.Exit(1) from None
            except KeyboardInterrupt:
                typer.echo("evfleet: interrupted; services stopped", err=True)
                raise typer.Exit(130) from None
            finally:
                if watch is not None:
                    watch.stop()
            bar.update(task, completed=total)
        from common.sim.results import read_summary

        print_day_table(read_summary(opts.out / "summary.json"))
        if cfg.fleet.source == "sessions":
            import json

            print_drivers_table({opts.policy or "fqi": json.loads((opts.out / "summary.json").read_text())["sessions"]})
        out.print(f"wrote {opts.out / 'summary.json'}, {opts.out / 'trace.csv'} (logs in {opts.out / 'logs'})")

    __import__("services.security", fromlist=["register"]).register(app)  # evfleet secure-profile
