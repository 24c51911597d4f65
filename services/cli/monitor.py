"""`evfleet monitor` (a terminal line per telemetry, or `--web`: a live page) and `evfleet report` (a finished
run as one HTML file); registered onto the main app."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Annotated

import typer

from services.cli.bus import ConnectOpt, ModeOpt, SiteOpt, _bus, _service_errors
from services.cli.helpers import ConfigOpt, UserError, check_out_dir, load_cli_config

DEFAULT_LISTEN = "127.0.0.1:8080"


def _web_options(listen: str, quiet_after: float | None) -> tuple:
    """The parsed --listen, the bound socket and the token; one-line UserErrors, before anything starts."""
    from services.webmon.app import TOKEN_ENV, TOKEN_PATTERN, bind, parse_listen, token_from_env

    try:
        where = parse_listen(listen)
    except ValueError as exc:
        raise UserError(f"--listen: {exc}") from None
    token = token_from_env(dict(os.environ))
    if token is not None and not re.fullmatch(TOKEN_PATTERN, token):
        raise UserError(f"{TOKEN_ENV}: 16 to 256 of A-Z a-z 0-9 . _ ~ - (e.g. python3 -c "
                        "'import secrets; print(secrets.token_urlsafe(24))')")
    if not where.loopback and token is None:
        raise UserError(f"--listen {listen}: not a loopback address, so the page needs a token: set {TOKEN_ENV}")
    try:
        sock = bind(where)
    except OSError as exc:
        raise UserError(f"--listen {listen}: {exc.strerror or exc}") from None
    return where, sock, token


def register(app: typer.Typer) -> None:
    """Add `monitor` and `report` to `app`."""

    @app.command()
    def monitor(
        count: Annotated[int | None, typer.Option(min=1, help="Exit after this many telemetry messages.")] = None,
        timeout: Annotated[float | None, typer.Option(help="Exit after this many seconds without a router or "
                                                      "without telemetry (default: wait forever); --web: "
                                                      "without a router only.")] = None,
        web: Annotated[bool, typer.Option("--web", help="Serve a live page (chart, EV table, counters, day "
                                          "summaries; with --site '*' every site's card and their total) "
                                          "instead of printing lines.")] = False,
        listen: Annotated[str, typer.Option(help="--web: HOST:PORT to serve on (port 0: a free one). Off "
                                            "loopback it needs EVFLEET_MONITOR_TOKEN.")] = DEFAULT_LISTEN,
        quiet_after: Annotated[float | None, typer.Option(help="Seconds without telemetry before a site counts as "
                                                          "stale (the page says 'no data since …'; the portfolio "
                                                          "total leaves it out). Default: 3 × the usual gap "
                                                          "between its telemetry messages, at least 5 s.")] = None,
        site: SiteOpt = "demo",
        connect: ConnectOpt = None,
        mode: ModeOpt = "client",
        config: ConfigOpt = None,
    ) -> None:
        """Show fleet power against the reference or PV, n_min/n_max, action and reward as they stream."""
        from zoneinfo import ZoneInfo

        if timeout is not None and not timeout > 0:  # also NaN
            raise UserError(f"--timeout: must be more than 0 seconds, not {timeout:g}")
        if web and count is not None:
            raise UserError("--count: the terminal monitor's; the web page runs until stopped")
        if quiet_after is not None and not quiet_after > 0:  # also NaN
            raise UserError(f"--quiet-after: must be more than 0 seconds, not {quiet_after:g}")
        from services.monitor import ALL_SITES

        cfg = load_cli_config(config)
        bus = _bus("portfolio" if site == ALL_SITES else site, connect, mode)
        if timeout is not None:  # zenoh's own wait for a router is bounded too
            bus = bus.model_copy(update={"connect_timeout_ms": max(1, round(timeout * 1000))})
        if web:
            _run_web(cfg, bus, site, listen, quiet_after, wait_forever=timeout is None)
            return
        from services.monitor import run_monitor

        zone = ZoneInfo(cfg.time.timezone)
        n = _service_errors(lambda: run_monitor(bus, zone, count=count, idle_timeout_s=timeout,
                                                on_ready=lambda m: typer.echo(f"monitor: {m}", err=True),
                                                site=site, control_s=cfg.time.control_step_min * 60.0,
                                                quiet_after=quiet_after))
        typer.echo(f"monitor: {n} telemetry messages", err=True)

    @app.command()
    def report(
        run_dir: Annotated[Path, typer.Argument(help="A finished run's directory (summary.json and trace.csv).",
                                                show_default=False)],
        out_file: Annotated[Path | None, typer.Option("--out", help="The HTML file to write (default "
                                                      "RUN_DIR/report.html).")] = None,
    ) -> None:
        """Render a finished run as one self-contained HTML file: the live page's chart, tiles and day table."""
        from services.webmon.run_report import ReportError, report_data, write_html

        try:
            data = report_data(run_dir)  # the run is checked before --out is touched
        except ReportError as exc:
            raise UserError(f"RUN_DIR: {exc}") from None
        target = out_file if out_file is not None else Path(run_dir) / "report.html"
        if target.is_dir():
            raise UserError(f"--out: {target} is a directory; give a file name, e.g. {target / 'report.html'}")
        check_out_dir(target.parent, "--out")
        try:
            path = write_html(data, target)
        except ReportError as exc:
            raise UserError(str(exc)) from None
        typer.echo(f"wrote {path}")


def _run_web(cfg, bus, site: str, listen: str, quiet_after: float | None, wait_forever: bool) -> None:
    from services.monitor import ALL_SITES
    from services.webmon.app import WebMonitor, serve
    from services.webmon.portfolio import PortfolioState
    from services.webmon.state import MonitorState

    where, sock, token = _web_options(listen, quiet_after)
    port = sock.getsockname()[1]
    portfolio = site == ALL_SITES
    state = PortfolioState(cfg, quiet_after_s=quiet_after) if portfolio else \
        MonitorState(cfg, site, quiet_after_s=quiet_after)
    web = WebMonitor(state, token=token, loopback_only=where.loopback)
    access = " (token required: open it once with ?token=… or send Authorization: Bearer …)" if token else ""
    what = "every site (the portfolio)" if portfolio else f"site {site}"
    typer.echo(f"monitor: serving {where.url(port)}{access}; read-only, {what}", err=True)

    def log(message: str) -> None:
        typer.echo(f"monitor: {message}", err=True)

    _service_errors(lambda: serve(web, sock, bus, log, wait_forever=wait_forever, site=site))
    typer.echo("monitor: stopped", err=True)
