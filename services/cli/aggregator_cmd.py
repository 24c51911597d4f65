"""`evfleet aggregator`: the aggregator service in lockstep with the simulator (`--learn`: Algorithm 1 on the bus)
or on the wall clock (`--live`, `--live --learn`: the site's own history, its nightly refit and the gate).
"""

from pathlib import Path
from typing import Annotated

import typer

from common.model.config import Case
from services.cli.bus import (
    ConnectOpt,
    EvsOpt,
    GammaOpt,
    IterOpt,
    LearnOpt,
    ModeOpt,
    PolicyOpt,
    RegressorOpt,
    SeedOpt,
    SiteOpt,
    TreesOpt,
    _bus,
    _drivers_for,
    _service_errors,
    _service_policy,
)
from services.cli.helpers import (
    ConfigOpt,
    DriversOpt,
    SessionsOpt,
    StartOpt,
    UserError,
    check_out_dir,
    load_cli_config,
)
from services.cli.site import ClockOriginOpt, ClockSpeedOpt, open_site, site_clock, site_db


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


def register(app: typer.Typer) -> None:
    """Add these commands to `app`."""
    app.command()(aggregator)
