"""What every command on the bus shares: the bus options (`--site`, `--connect`, `--mode`, …), the bus a service
builds from them and its credentials, the policy a service acts with, and a service body's exit codes.

The commands are in `services.cli.service_cmds` (one per service), `services.cli.aggregator_cmd` and
`services.cli.up_cmd` (`evfleet up`, the embedded default).
"""

from pathlib import Path
from typing import Annotated

import typer

from services.cli.helpers import (
    UserError,
    policy_help,
    resolve_drivers,
)

PolicyOpt = Annotated[str | None, typer.Option(help=policy_help())]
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
