"""`evfleet`: the command-line front door.

Every command takes `--config FILE` (TOML or JSON). A bad argument, option or file exits 2 with
one readable line on stderr — never a traceback. The commands live in `offline` (simulate, train,
calibrate, config), `evaluate` (evaluate, reproduce), `bus` (the services, `up`, `monitor`,
`schema`, `secure-profile`) and `model` (a site's models and history); what they share is in `helpers`.
"""

from __future__ import annotations

import sys
from importlib import metadata
from typing import Annotated

import typer
from typer.exceptions import TyperException

from common.model.config import ConfigError
from services.cli import aggregator_cmd, evaluate, monitor, offline, service_cmds, up_cmd
from services.cli.helpers import UserError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},  # inherited by every command
    help="evfleet: an EV-fleet charging aggregator that learns when to charge which car.",
)


def version() -> str:
    """The installed evfleet's version (the package metadata), or "unknown" when not installed."""
    try:
        return metadata.version("evfleet")
    except metadata.PackageNotFoundError:
        return "unknown"


def _print_version(value: bool) -> None:
    if value:
        print(f"evfleet {version()}")
        raise typer.Exit(0)


@app.callback()
def _root(
    show_version: Annotated[bool, typer.Option("--version", callback=_print_version, is_eager=True,
                                               help="Print the version and exit.")] = False,
) -> None:
    pass


offline.register(app)
evaluate.register(app)
service_cmds.register(app)
aggregator_cmd.register(app)
up_cmd.register(app)
__import__("services.security", fromlist=["register"]).register(app)  # evfleet secure-profile
monitor.register(app)
__import__("services.cli.ocpp", fromlist=["register"]).register(app)  # evfleet ocpp-gateway
__import__("services.cli.openadr", fromlist=["register"]).register(app)  # evfleet openadr-ven, openadr-vtn
__import__("services.cli.model", fromlist=["register"]).register(app)  # evfleet model …, evfleet history export


def main(argv: list[str] | None = None) -> None:
    """Console entry point: run the app, turning every user mistake into one line and exit 2."""
    command = typer.main.get_command(app)
    try:
        code = command.main(args=argv, prog_name="evfleet", standalone_mode=False)
    except typer.Abort:
        print("evfleet: aborted", file=sys.stderr)
        sys.exit(130)
    except TyperException as exc:  # usage errors and bad parameters
        message = exc.format_message()
        if message:  # an empty one is "no arguments: help shown"
            print(f"evfleet: error: {message}", file=sys.stderr)
        sys.exit(2)
    except (UserError, ConfigError) as exc:
        print(f"evfleet: error: {exc}", file=sys.stderr)
        sys.exit(2)
    sys.exit(code if isinstance(code, int) else 0)
