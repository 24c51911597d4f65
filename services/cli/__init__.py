"""`evfleet`: the command-line front door.

Every command takes `--config FILE` (TOML or JSON). A bad argument, option or file exits 2 with
one readable line on stderr — never a traceback. The commands live in `offline` (simulate, train,
calibrate, config), `evaluate` (evaluate, reproduce) and `bus` (the services, `up`, `monitor`,
`schema`, `secure-profile`); what they share is in `helpers`.
"""

from __future__ import annotations

import sys

import typer
from typer.exceptions import TyperException

from common.model.config import ConfigError
from services.cli import bus, evaluate, offline
from services.cli.helpers import UserError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="evfleet: an EV-fleet charging aggregator that learns when to charge which car.",
)
offline.register(app)
evaluate.register(app)
bus.register(app)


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
