"""The per-service commands (what `docker-compose.yml` runs): `schema`, `router`, `charger-sim`, `pv-feed`,
`reference-feed`, `portfolio`. The aggregator's is `services.cli.aggregator_cmd`, `up`'s `services.cli.up_cmd`.
"""

from pathlib import Path
from typing import Annotated

import typer

from common.model.config import Case
from services.cli.bus import (
    PROTOCOLS,
    AOnlyOpt,
    ConnectOpt,
    EvsOpt,
    ModeOpt,
    NotDrawingOpt,
    NotFollowingOpt,
    SeedOpt,
    SiteOpt,
    _bus,
    _bus_error,
    _service_errors,
    _write_stats,
)
from services.cli.helpers import (
    ConfigOpt,
    SessionsOpt,
    StartOpt,
    UserError,
    check_out_dir,
    load_cli_config,
)
from services.cli.site import ClockOriginOpt, ClockSpeedOpt, site_clock


def schema(out_dir: Annotated[Path, typer.Option("--out", help="Directory for <message>.schema.json.")] = Path(
    "out/schema")) -> None:
    """Write the JSON Schema of every bus message (the contract a gateway codes against)."""
    from common.wire.schema import write_schemas

    check_out_dir(out_dir)
    for p in write_schemas(out_dir):
        typer.echo(str(p))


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


def register(app: typer.Typer) -> None:
    """Add these commands to `app`."""
    app.command()(schema)
    app.command()(router)
    app.command("charger-sim")(charger_sim)
    app.command("pv-feed")(pv_feed)
    app.command("reference-feed")(reference_feed)
    app.command()(portfolio)
