"""The `evfleet` commands that run the services on the bus; registered onto the main app.

`evfleet up` is the embedded default: a router and the three services as separate processes on
loopback, in lockstep. The per-service commands are what `docker-compose.yml` runs.
"""


import signal
from pathlib import Path
from typing import Annotated

import typer

SiteOpt = Annotated[str, typer.Option("--site", envvar="EVFLEET_SITE", help="Deployment name in every key.")]
ConnectOpt = Annotated[
    list[str] | None,
    typer.Option("--connect", envvar="EVFLEET_CONNECT",
                 help="Zenoh endpoint to connect to (repeatable); default tcp/127.0.0.1:7447."),
]
ModeOpt = Annotated[str, typer.Option("--mode", envvar="EVFLEET_MODE", help="Zenoh mode: client or peer.")]
SeedOpt = Annotated[int | None, typer.Option(help="Seed of every random stream (default: the config's).")]
EvsOpt = Annotated[int | None, typer.Option(help="Fleet size (default: the config's, 100).")]


def _bus(site: str, connect: list[str] | None, mode: str = "client"):
    from pydantic import ValidationError

    from common.bus import DEFAULT_PORT, BusConfig
    from common.cli import UserError

    eps: list[str] = []
    for c in connect or [f"tcp/127.0.0.1:{DEFAULT_PORT}"]:
        eps += [e.strip() for e in c.split(",") if e.strip()]  # the env var may hold a list
    try:
        return BusConfig(site=site, mode=mode, connect=tuple(eps))
    except ValidationError as exc:
        e = exc.errors()[0]
        raise UserError(f"--{e['loc'][0]}: {e['msg']}") from None


def _policy(policy: str | None, model: Path | None, config, case):
    """A baseline by name, or a trained model through the learner's `load_policy`."""
    from common.cli import UserError

    if (policy is None) == (model is None):
        raise UserError("give exactly one of --policy NAME or --model PATH")
    if policy is not None:
        from common.policy import make_policy

        try:
            return make_policy(policy)
        except ValueError as exc:
            raise UserError(f"--policy: {exc}") from None
    try:
        from common.fqi import load_policy
    except ImportError:
        raise UserError("--model: this build has no learner (common.fqi.load_policy); use --policy NAME") from None
    if not model.exists():
        raise UserError(f"--model: no such file {model}")
    try:
        return load_policy(model, config, case)
    except Exception as exc:  # a file the learner cannot read is the user's to fix, in one line
        raise UserError(f"--model: {model}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None


def _terminate_on_sigterm() -> None:
    # SIGTERM (docker stop, `evfleet up` stopping us) unwinds like Ctrl-C, so sessions close in
    # `finally` and the process never hangs on exit.
    def handler(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def _service_errors(fn):
    """Run a service body; a lost peer is one line and exit 1, Ctrl-C is 130."""
    from common.bus import BusTimeoutError

    _terminate_on_sigterm()
    try:
        return fn()
    except BusTimeoutError as exc:
        typer.echo(f"evfleet: error: {exc}", err=True)
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        raise typer.Exit(130) from None


def register(app: typer.Typer) -> None:
    """Add the service commands to `app`."""
    from common.cli import ConfigOpt
    from common.config import Case

    @app.command()
    def schema(out_dir: Annotated[Path, typer.Option("--out", help="Directory for <message>.schema.json.")] = Path(
        "out/schema")) -> None:
        """Write the JSON Schema of every bus message (the contract a gateway codes against)."""
        from common.messages import write_schemas

        for p in write_schemas(out_dir):
            typer.echo(str(p))

    @app.command()
    def router(
        listen: Annotated[list[str] | None, typer.Option(envvar="EVFLEET_LISTEN",
                                                         help="Endpoint to listen on (repeatable).")] = None,
        config: ConfigOpt = None,
    ) -> None:
        """Run a Zenoh router in Python (no separate binary) until Ctrl-C or SIGTERM."""
        import threading

        from common.bus import DEFAULT_PORT, BusConfig, open_session
        from common.cli import UserError, _config

        _config(config)
        eps = tuple(listen or [f"tcp/0.0.0.0:{DEFAULT_PORT}"])
        try:
            bus = BusConfig(mode="router", connect=(), listen=eps)
        except ValueError as exc:
            raise UserError(f"--listen: {exc}") from None

        def body() -> None:
            with open_session(bus):
                typer.echo(f"evfleet router listening on {', '.join(eps)}", err=True)
                threading.Event().wait()

        _service_errors(body)

    @app.command("charger-sim")
    def charger_sim(
        days: Annotated[int, typer.Option(min=1, help="Days to simulate.")] = 1,
        speed: Annotated[float, typer.Option(min=0, help="0: lockstep, as fast as possible; X: X× real time.")] = 0.0,
        batch: Annotated[bool, typer.Option(help="One batched status message per step (large fleets).")] = False,
        wait_for: Annotated[str, typer.Option(help="Services to wait for before step 0.")] = "aggregator,pv_feed",
        seed: SeedOpt = None,
        evs: EvsOpt = None,
        site: SiteOpt = "demo",
        connect: ConnectOpt = None,
        mode: ModeOpt = "client",
        config: ConfigOpt = None,
    ) -> None:
        """The simulated stations: publish every EV's status each step, apply the commands."""
        from common.cli import _config
        from services.charger_sim.service import SimOptions, run_charger_sim

        cfg = _config(config, seed, None, evs)
        bus = _bus(site, connect, mode)
        opts = SimOptions(days=days, speed=speed, batch=batch,
                          wait_for=tuple(s.strip() for s in wait_for.split(",") if s.strip()))
        stats = _service_errors(lambda: run_charger_sim(cfg, bus, opts))
        typer.echo(f"charger_sim: {stats['steps']} steps, {stats['statuses']} statuses out, "
                   f"{stats['commands']} commands in, rejected {stats['rejected']}", err=True)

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
        config: ConfigOpt = None,
    ) -> None:
        """Publish PV every simulation step (answering the simulator's ticks)."""
        from common.cli import _config
        from services.pv_feed.service import PVOptions, run_pv_feed

        cfg = _config(config, seed, None, evs)
        bus = _bus(site, connect, mode)
        opts = PVOptions(feed_id=feed_id, csv=csv)
        from services.pv_feed.service import PVFeed

        PVFeed(cfg, opts)  # a bad CSV fails here, before joining the bus
        n = _service_errors(lambda: run_pv_feed(cfg, bus, opts))
        typer.echo(f"pv_feed: {n} samples out", err=True)

    @app.command()
    def aggregator(
        case: Annotated[Case, typer.Option(help="Objective: load following, ramp service or PV.")] = Case.load,
        policy: Annotated[str | None, typer.Option(help="A baseline by name.")] = None,
        model: Annotated[Path | None, typer.Option(help="A trained model (the learner's file).")] = None,
        out_dir: Annotated[Path | None, typer.Option("--out", help="Write summary.json and trace.csv here.")] = None,
        feed_id: Annotated[str, typer.Option(help="The PV feed to follow.")] = "site",
        seed: SeedOpt = None,
        evs: EvsOpt = None,
        site: SiteOpt = "demo",
        connect: ConnectOpt = None,
        mode: ModeOpt = "client",
        config: ConfigOpt = None,
    ) -> None:
        """Keep the fleet view from statuses, act with a policy, command every plugged EV."""
        from common.cli import _config
        from services.aggregator.service import AggregatorOptions, run_aggregator, write_results

        cfg = _config(config, seed, case, evs)
        bus = _bus(site, connect, mode)
        pol = _policy(policy, model, cfg, case)
        result = _service_errors(lambda: run_aggregator(cfg, bus, case, pol, AggregatorOptions(feed_id=feed_id)))
        if out_dir is not None:
            write_results(result, cfg, out_dir)
        for d in result.days:
            typer.echo(f"aggregator: day {d.day} reward {d.reward:.6g} misses {d.deadline_misses}", err=True)

    @app.command()
    def up(
        case: Annotated[Case, typer.Option(help="Objective: load following, ramp service or PV.")] = Case.load,
        policy: Annotated[str | None, typer.Option(help="A baseline by name.")] = None,
        model: Annotated[Path | None, typer.Option(help="A trained model (the learner's file).")] = None,
        days: Annotated[int, typer.Option(min=1, max=3650, help="Days to simulate.")] = 1,
        speed: Annotated[float, typer.Option(min=0, help="0: lockstep, as fast as possible; X: X× real time.")] = 0.0,
        out_dir: Annotated[Path, typer.Option("--out", help="Directory for summary.json, trace.csv, logs.")] = Path(
            "out/up"),
        seed: SeedOpt = None,
        evs: EvsOpt = None,
        batch: Annotated[bool, typer.Option(help="Batched statuses and commands (large fleets).")] = False,
        port: Annotated[int | None, typer.Option(help="Router port on 127.0.0.1 (default: a free one).")] = None,
        config: ConfigOpt = None,
    ) -> None:
        """Start a router and the three services as processes, run in lockstep, stop them all."""
        from common.cli import _config
        from services.runner import UpOptions, run_up

        cfg = _config(config, seed, case, evs)
        _policy(policy, model, cfg, case)  # fail fast, before any process starts
        run_up(UpOptions(case=case, policy=policy, model=model, days=days, speed=speed, out=out_dir, seed=seed,
                         evs=evs, batch=batch, port=port, config=config), cfg)

    @app.command()
    def monitor(
        count: Annotated[int | None, typer.Option(help="Exit after this many telemetry messages.")] = None,
        timeout: Annotated[float | None, typer.Option(help="Exit after this many seconds without telemetry.")]
        = None,
        site: SiteOpt = "demo",
        connect: ConnectOpt = None,
        mode: ModeOpt = "client",
        config: ConfigOpt = None,
    ) -> None:
        """Show fleet power against the reference or PV, n_min/n_max, action and reward as they stream."""
        from zoneinfo import ZoneInfo

        from common.cli import _config
        from services.monitor import run_monitor

        cfg = _config(config)
        bus = _bus(site, connect, mode)
        zone = ZoneInfo(cfg.time.timezone)
        n = _service_errors(lambda: run_monitor(bus, zone, count=count, idle_timeout_s=timeout))
        typer.echo(f"monitor: {n} telemetry messages", err=True)
