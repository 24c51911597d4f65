"""`evfleet ocpp-gateway`: the OCPP 2.0.1 and 1.6J gateway (services/ocpp_gateway, docs/ocpp.md)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from services.cli.bus import ConnectOpt, ModeOpt, SiteOpt, _bus, _service_errors
from services.cli.helpers import UserError


def register(app: typer.Typer) -> None:
    """Add `evfleet ocpp-gateway` to `app`."""

    @app.command("ocpp-gateway")
    def ocpp_gateway(
        listen: Annotated[str, typer.Option(help="Where stations connect: ws://HOST:PORT (wss:// for security "
                                            "profile 2); a station at ws://HOST:PORT/<station_id>.")]
        = "ws://0.0.0.0:9000",
        config: Annotated[Path | None, typer.Option("--config", help="The gateway's file (TOML or JSON): stations, "
                                                    "id tokens, defaults, fail-safe, security, closed loop "
                                                    "(docs/ocpp.md).")]
        = None,
        lockstep: Annotated[bool, typer.Option("--lockstep", help="Sim mode: a batch per simulator tick, and a step's "
                                               "ack once its profiles are answered (`evfleet up --stations "
                                               "ocpp|ocpp16`).")]
        = False,
        stats_out: Annotated[Path | None, typer.Option("--stats", help="Write the gateway's counters here (JSON) "
                                                       "when it stops.")] = None,
        site: SiteOpt = "demo",
        connect: ConnectOpt = None,
        mode: ModeOpt = "client",
    ) -> None:
        """A CSMS for OCPP 2.0.1 and 1.6J charging stations, bridged to the evfleet bus."""
        from services.ocpp_gateway.config import load_config, load_credentials
        from services.ocpp_gateway.service import GatewayOptions, parse_listen, run_gateway

        try:
            parse_listen(listen)
        except ValueError as exc:
            raise UserError(f"--listen: {exc}") from None
        try:
            cfg = load_config(config)
            creds = load_credentials(cfg.credentials) if cfg.credentials is not None else None
        except ValueError as exc:
            raise UserError(f"--config: {exc}") from None
        if listen.startswith("wss://") and cfg.security_profile != 2:
            raise UserError("--listen wss:// is security profile 2: set security_profile = 2 with tls_cert and tls_key")
        if cfg.security_profile == 2 and not listen.startswith("wss://"):
            raise UserError("security_profile 2 runs over TLS: --listen wss://HOST:PORT")
        bus = _bus(site, connect, mode)
        stats: dict = {}

        def body() -> None:
            stats.update(run_gateway(cfg, bus, GatewayOptions(listen=listen, lockstep=lockstep), creds))

        try:
            _service_errors(body)
        except OSError as exc:  # the port is taken, the address is not ours
            raise UserError(f"--listen: {listen}: {exc.strerror or exc}") from None
        finally:
            if stats_out is not None and stats:
                stats_out.parent.mkdir(parents=True, exist_ok=True)
                stats_out.write_text(json.dumps(stats, indent=2, sort_keys=True) + "\n", encoding="utf-8")
