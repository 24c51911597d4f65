"""`evfleet up`, the embedded default: a router and the services as separate processes on loopback, in
lockstep (`--sites N`: a router mesh and its sites).
"""

import contextlib
from pathlib import Path
from typing import Annotated

import typer

from common.model.config import Case
from services.cli.bus import (
    STATIONS,
    AOnlyOpt,
    EvsOpt,
    GammaOpt,
    IterOpt,
    LearnOpt,
    NotDrawingOpt,
    NotFollowingOpt,
    PolicyOpt,
    RegressorOpt,
    SeedOpt,
    TreesOpt,
    _drivers_for,
    _policy,
)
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
)
from services.cli.site import remove_history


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
                     sessions=sessions, start=start.date() if start is not None else None, drivers=drivers,
                     replay=cfg.fleet.source == "sessions")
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


def register(app: typer.Typer) -> None:
    """Add these commands to `app`."""
    app.command()(up)
