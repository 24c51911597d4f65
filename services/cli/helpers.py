"""What every `evfleet` command shares: the consoles, one-line errors, the config, progress and tables.

A bad argument, option or file raises `UserError` (or `ConfigError`): `services.cli.main` prints
it as one line and exits 2 — never a traceback.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Annotated

import typer
from pydantic import BaseModel, ValidationError
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from common.model.config import Case, Config, load_config
from common.sim.records import SimResult

out = Console()
err = Console(stderr=True)


class UserError(Exception):
    """A mistake in what the user asked for; shown as one line, exit code 2."""


ConfigOpt = Annotated[
    Path | None, typer.Option("--config", "-c", help="TOML or JSON file overriding the defaults.")
]


def validated(model: type[BaseModel], **values: object) -> BaseModel:
    try:
        return model.model_validate(values)
    except ValidationError as exc:
        e = exc.errors()[0]
        raise UserError(f"--{'.'.join(str(p) for p in e['loc'])}: {e['msg']}") from None


def check_out_dir(path: Path, option: str = "--out") -> Path:
    """The output directory `path`, created; a one-line `UserError` naming `option` if it cannot be one.

    Every command that writes files calls this before doing any work, so a run never ends (after
    minutes) in a traceback because its results have nowhere to go. Refused: an existing path that
    is not a directory, a path under a regular file, a directory this process cannot write to.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{option}: {path} is a file, not a directory")
    ancestor = path
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise UserError(f"{option}: cannot create {path}: {ancestor} is not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        what = "cannot write to" if ancestor == path else f"cannot create {path}: no write permission in"
        raise UserError(f"{option}: {what} {ancestor}")
    try:
        path.mkdir(parents=True, exist_ok=True)
        # A probe: the permission bits are not the whole story (read-only mounts, ACLs, quotas).
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise UserError(f"{option}: cannot write to {path}: {exc.strerror or type(exc).__name__}") from None
    return path


def load_cli_config(path: Path | None, seed: int | None = None, case: Case | None = None,
            evs: int | None = None) -> Config:
    """The run's configuration: the defaults, a `--config` file over them, then the command's options."""
    cfg = load_config(path)
    cfg = cfg.with_overrides(seed=seed, case=case.value if case is not None else None)
    return cfg.with_fleet_size(evs) if evs is not None else cfg


def progress() -> Progress:
    """A progress bar on stderr (only on a terminal; it vanishes when done)."""
    return Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=err, transient=True, disable=not err.is_terminal,
    )


def print_day_table(result: SimResult) -> None:
    """The day summaries of a run as a table on stdout."""
    pv = result.case is Case.pv
    table = Table(title=f"{result.case.value} case under {result.policy}")
    cols = ["day", "reward", "energy kWh", "forced", "misses"]
    cols += ["PV kWh", "PV used", "weather/I2"] if pv else ["ref kWh", "RMSE kW"]
    for c in cols:
        table.add_column(c, justify="right")
    for d in result.days:
        row = [str(d.day), f"{d.reward:,.1f}", f"{d.energy_kwh:,.1f}", str(d.forced), str(d.deadline_misses)]
        if pv:
            util = "—" if d.pv_utilisation is None else f"{d.pv_utilisation:.1%}"
            row += [f"{d.pv_kwh:,.1f}", util, f"{d.weather_class}/{d.forecast_class}"]
        else:
            row += [f"{d.reference_kwh:,.1f}", f"{d.tracking_rmse_kw:.2f}"]
        table.add_row(*row)
    out.print(table)
