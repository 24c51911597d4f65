"""`evfleet openadr-ven` (the site as an OpenADR 2.0b VEN) and `evfleet openadr-vtn` (a lab VTN); docs/openadr.md."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from services.cli.bus import ConnectOpt, EvsOpt, ModeOpt, SeedOpt, SiteOpt, _bus, _service_errors
from services.cli.helpers import ConfigOpt, SessionsOpt, StartOpt, UserError, load_cli_config


def _check_url(url: str, option: str) -> str:
    from urllib.parse import urlparse

    u = urlparse(url)
    if u.scheme not in ("http", "https") or not u.hostname:
        raise UserError(f"{option}: {url!r}: an http:// or https:// URL of the VTN")
    return url


def register(app: typer.Typer) -> None:
    """Add the OpenADR commands to `app`."""

    @app.command("openadr-ven")
    def openadr_ven(
        vtn_url: Annotated[str, typer.Option("--vtn-url", envvar="EVFLEET_VTN_URL", help="The VTN's OpenADR 2.0b "
                                             "endpoint, e.g. https://vtn.example/OpenADR2/Simple/2.0b.")],
        ven_name: Annotated[str, typer.Option("--ven-name", envvar="EVFLEET_VEN_NAME", help="Our venName at the "
                                              "VTN (the programme's enrolment).")],
        sim_clock: Annotated[bool, typer.Option("--sim-clock", help="Follow the simulator's ticks as the clock "
                                                "(`evfleet up --reference openadr`).")] = False,
        stats_out: Annotated[Path | None, typer.Option("--stats", help="Write the VEN's counters here (JSON) when "
                                                       "it stops.")] = None,
        seed: SeedOpt = None,
        evs: EvsOpt = None,
        site: SiteOpt = "demo",
        connect: ConnectOpt = None,
        mode: ModeOpt = "client",
        sessions: SessionsOpt = None,
        start: StartOpt = None,
        config: ConfigOpt = None,
    ) -> None:
        """Be the site's OpenADR VEN: the VTN's events become the curve on evfleet/<site>/reference.

        Its settings are the `openadr` section of --config (docs/openadr.md)."""
        import json

        from services.openadr_ven.service import VenOptions, run_openadr_ven
        from services.reference_feed.curve import load_curve

        _check_url(vtn_url, "--vtn-url")
        if not ven_name.strip():
            raise UserError("--ven-name: empty")
        cfg = load_cli_config(config, seed, None, evs, sessions, start)
        ven = cfg.openadr
        # The files are checked here, not when the common config is read: other services never open them.
        if (bad := ven.security.unreadable()) is not None:
            raise UserError(f"--config: openadr.security.{bad}")
        if ven.base_curve is not None:
            try:  # a bad file fails here, before joining the bus
                load_curve(ven.base_curve, cfg.time.calendar().zone)
            except ValueError as exc:
                raise UserError(f"--config: openadr.base_curve: {exc}") from None
        if ven.security.cert is not None and not vtn_url.startswith("https://"):
            raise UserError("--vtn-url: a VEN with a certificate talks TLS: an https:// URL")
        bus = _bus(site, connect, mode)
        stats: dict = {}

        def body() -> None:
            stats.update(run_openadr_ven(cfg, bus, VenOptions(vtn_url=vtn_url, ven_name=ven_name, sim_clock=sim_clock)))

        try:
            _service_errors(body)
        finally:
            if stats_out is not None and stats:
                stats_out.parent.mkdir(parents=True, exist_ok=True)
                stats_out.write_text(json.dumps(stats, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        typer.echo(f"openadr_ven: {stats.get('published', 0)} schedules published; counts "
                   f"{json.dumps({k: v for k, v in stats.items() if k != 'published'}, sort_keys=True)}", err=True)

    @app.command("openadr-vtn")
    def openadr_vtn(
        listen: Annotated[str, typer.Option(help="host:port to serve on (loopback: a lab).")] = "127.0.0.1:8080",
        case: Annotated[str, typer.Option(help="The case whose simulated purchased curve it sends (load, ramp), as "
                                          "the simulator would publish it.")] = "load",
        days: Annotated[int, typer.Option(min=1, max=3650, help="Days of the curve (two more are sent: the "
                                          "look-ahead).")] = 1,
        curve: Annotated[Path | None, typer.Option("--curve", help="Send this curve file's dated schedules instead "
                                                   "(CSV or JSON as `reference-feed --file`).")] = None,
        ven_name: Annotated[list[str] | None, typer.Option("--ven-name", help="Register only these VENs "
                                                           "(repeatable; default any).")] = None,
        poll: Annotated[float, typer.Option(min=1, help="Poll period offered to the VENs, seconds.")] = 1.0,
        report: Annotated[float, typer.Option(min=1, help="TELEMETRY_USAGE interval asked, seconds.")] = 10.0,
        reports_out: Annotated[Path | None, typer.Option("--reports-out", help="Write the reports received and "
                                                         "the VENs' opts here (JSON) when it stops.")] = None,
        seed: SeedOpt = None,
        evs: EvsOpt = None,
        sessions: SessionsOpt = None,
        start: StartOpt = None,
        config: ConfigOpt = None,
    ) -> None:
        """A lab VTN (openleadr's OpenADRServer) that sends a purchased curve as LOAD_DISPATCH setpoints."""
        from common.model.config import Case
        from common.sim.simulator import REFERENCE_DAYS_AHEAD, simulated_reference
        from services.openadr_ven.vtn import LabVtn, run_lab_vtn
        from services.reference_feed.curve import CurveFeeder, load_curve

        host, _, port = listen.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise UserError(f"--listen: {listen!r}: host:port")
        if case not in ("load", "ramp"):
            raise UserError(f"--case: {case!r}: load or ramp (the pv case buys no curve)")
        cfg = load_cli_config(config, seed, Case(case), evs, sessions, start)
        if curve is not None:
            schedules = CurveFeeder(load_curve(curve, cfg.time.calendar().zone), cfg.time.calendar()).due(
                cfg.time.calendar().epoch_s)
        else:
            start_s, step_s, values = simulated_reference(cfg, Case(case), 0, days + REFERENCE_DAYS_AHEAD)
            schedules = [(start_s, step_s, values.tolist())]
        epoch = cfg.time.calendar().epoch_s
        # The lab's clock, for the events' status: the simulated day starts at the config's epoch.
        vtn = LabVtn(host=host, port=int(port), poll_s=poll, report_s=report, ven_names=tuple(ven_name or ()),
                     now=lambda: epoch)
        n = _service_errors(lambda: run_lab_vtn(vtn, schedules, reports_out))
        typer.echo(f"openadr_vtn: {n} report values received", err=True)
