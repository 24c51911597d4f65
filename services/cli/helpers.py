"""What every `evfleet` command shares: the consoles, one-line errors, the config, progress and tables.

A bad argument, option or file raises `UserError` (or `ConfigError`): `services.cli.main` prints
it as one line and exits 2 — never a traceback.
"""

from __future__ import annotations

import os
import tempfile
import textwrap
from datetime import date, datetime
from pathlib import Path
from typing import Annotated

import typer
from pydantic import BaseModel, ValidationError
from rich import box
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from common.model.config import Case, Config, ConfigError, load_config, parse_config
from common.model.validation import first_error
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
        where, msg = first_error(exc)
        raise UserError(f"--{where}: {msg}" if where else msg) from None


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


SessionsOpt = Annotated[Path | None, typer.Option(
    "--sessions", help="Replay recorded charging sessions (ACN-Data CSV(.gz) or JSON export) as the fleet: one EV "
                       "slot per station (fleet.source = 'sessions').")]
StartOpt = Annotated[datetime | None, typer.Option(
    "--start", formats=["%Y-%m-%d"], help="Sessions: the first local day replayed (default: the file's first).")]


def load_cli_config(path: Path | None, seed: int | None = None, case: Case | None = None,
            evs: int | None = None, sessions: Path | None = None, start: date | datetime | None = None) -> Config:
    """The run's configuration: the defaults, a `--config` file over them, then the command's options.

    `--sessions FILE` (or `[fleet] source = "sessions"`) makes the fleet a replay of the file's sessions:
    its stations are the fleet and `--start` (or `fleet.sessions_start`) its first day (docs/design.md §9.6).
    """
    from common.model.sessions import resolve_sessions

    cfg = load_config(path)
    cfg = cfg.with_overrides(seed=seed, case=case.value if case is not None else None)
    if sessions is not None or start is not None:
        data = cfg.model_dump(mode="json")
        if sessions is not None:
            data["fleet"] |= {"source": "sessions", "sessions_file": str(sessions)}
        if start is not None:
            if data["fleet"]["source"] != "sessions":
                raise UserError("--start: only a sessions replay (--sessions FILE) has a first day to choose")
            day = start.date() if isinstance(start, datetime) else start
            data["fleet"]["sessions_start"] = day.isoformat()
        cfg = parse_config(data)
    if cfg.fleet.source == "sessions":
        if evs is not None:
            raise UserError("--evs: a sessions replay's fleet is its file's stations")
        return resolve_sessions(cfg)
    if evs is None:
        return cfg
    try:
        return cfg.with_fleet_size(evs)
    except ConfigError as exc:  # named as the user gave it (`fleet.n_evs` is the config file's name)
        raise UserError(f"--evs: {str(exc).removeprefix('fleet.n_evs: ')}") from None


def progress() -> Progress:
    """A progress bar on stderr (only on a terminal; it vanishes when done)."""
    return Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=err, transient=True, disable=not err.is_terminal,
    )


def fitted_table(title: str, heads: list[str], rows: list[list[str]], caption: str | None = None,
                 left: int = 0) -> Table:
    """A table that fits a narrow terminal (80 columns) instead of cutting its cells ("-2,165,7…"): one space
    between columns, each column as wide as its longest cell line (a caller splits a cell of two figures into
    two lines) or header word, the header wrapped to that width; cells fold only on a terminal too narrow even
    for that. The first `left` columns are text, the others right-aligned figures."""
    table = Table(title=title, caption=caption, box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 0),
                  show_edge=False, caption_justify="left")
    for i, head in enumerate(heads):
        widest = max((len(line) for r in rows for line in r[i].splitlines()), default=1)
        width = max(widest, *(len(w) for w in head.split()))
        table.add_column("\n".join(textwrap.wrap(head, width)), justify="left" if i < left else "right",
                         overflow="fold")
    for r in rows:
        table.add_row(*r)
    return table


def print_day_table(result: SimResult) -> None:
    """The day summaries of a run as a table on stdout."""
    pv = result.case is Case.pv
    cols = ["day", "reward", "energy kWh", "forced", "misses"]
    cols += ["PV kWh", "PV used", "weather/I2"] if pv else ["ref kWh", "RMSE kW"]
    rows = []
    for d in result.days:
        row = [str(d.day), f"{d.reward:,.1f}", f"{d.energy_kwh:,.1f}", str(d.forced), str(d.deadline_misses)]
        if pv:
            util = "—" if d.pv_utilisation is None else f"{d.pv_utilisation:.1%}"
            row += [f"{d.pv_kwh:,.1f}", util, f"{d.weather_class}/{d.forecast_class}"]
        else:
            row += [f"{d.reference_kwh:,.1f}", f"{d.tracking_rmse_kw:.2f}"]
        rows.append(row)
    caption = (WEATHER_NOTE if pv else None)
    out.print(fitted_table(f"{result.case.value} case under {result.policy}", cols, rows, caption))


# What the day table's weather/I2 column holds (docs/design.md §5.3): the day's weather class, then the day-ahead
# forecast of it that the state carries as I2 (right with probability pv.forecast_accuracy).
WEATHER_NOTE = "weather/I2: the day's weather class / its day-ahead forecast (state I2); 1 cloudy, 2 partly, 3 clear"


def note_sessions(cfg: Config) -> None:
    """A sessions replay: say on stderr what its file held and what was skipped (by line, with the reason)."""
    if cfg.fleet.source != "sessions":
        return
    from common.model.sessions import load_sessions

    f = load_sessions(cfg.fleet.sessions_file)  # type: ignore[arg-type]
    err.print(f.report_line(), markup=False, highlight=False, soft_wrap=True)
    for p in f.problems[3:]:
        err.print(f"  skipped {p}", markup=False, highlight=False, soft_wrap=True)


def replay_days(cfg: Config, days: int | None, default: int) -> int:
    """`--days`, or for a sessions replay the file's days from its first replayed day (else `default`)."""
    if days is not None:
        return days
    if cfg.fleet.source != "sessions":
        return default
    from common.model.sessions import build_replay

    n = build_replay(cfg).days(cfg)
    if n < 1:
        raise UserError(f"--start: no session of {cfg.fleet.sessions_file} arrives on or after "
                        f"{cfg.fleet.sessions_start}")
    return n


DRIVER_COLUMNS = (("sess.", "sessions", "d"), ("dflt", "assumed", "d"), ("asked kWh", "requested_kwh", ",.0f"),
                  ("got kWh", "delivered_kwh", ",.0f"), ("got", "delivered_share", ".0%"),
                  ("served", "served", "d"), ("early kWh (n)", "left_early", None),
                  ("ctrl kWh (n)", "controller", None), ("unreach. kWh (n)", "unreachable", None),
                  ("overst.", "overstays", "d"))


def drivers_cells(block: dict) -> list[str]:
    """A real-driver block (`common.model.sessions.drivers_summary`) as table cells, in `DRIVER_COLUMNS` order."""
    cells = []
    for _, key, spec in DRIVER_COLUMNS:
        v = block.get(key)
        if spec is None:
            cells.append(f"{block[key + '_kwh']:,.0f} ({v})")
        else:
            cells.append("—" if v is None else format(v, spec))
    return cells


def print_drivers_table(blocks: dict[str, dict], title: str = "real drivers") -> None:
    """Real-driver figures per policy (a sessions replay) as a table on stdout."""
    heads = ["policy", *(head for head, _, _ in DRIVER_COLUMNS)]
    # kWh over its count (n) in one cell: two lines, so that the table fits 80 columns
    rows = [[name, *(c.replace(" (", "\n(") for c in drivers_cells(block))] for name, block in blocks.items()]
    out.print(fitted_table(title, heads, rows, left=1))


DriversOpt = Annotated[str | None, typer.Option(
    "--drivers", help="The driver model dispatch plans departures with (docs/design.md §9.7): 'fit' (fit it on the "
                      "replay's stays that left before its first day), 'none', or a drivers.npz from `evfleet "
                      "train --sessions`; default: fit for a sessions replay, none otherwise (a model that reads "
                      "it: the drivers.npz beside it).")]
DRIVERS_FILE = "drivers.npz"


def resolve_drivers(option: str | None, cfg: Config, model: Path | None = None, needed: bool = False,
                    targets: tuple[str, ...] | None = None):
    """The driver model `--drivers` asks for (None: none), checked: `fit` needs a sessions replay with enough
    history, a file must be a driver model, a model that reads its inputs (`needed`) must get one. `targets`:
    what a fitted one predicts (default both: its calibration reports the energy too)."""
    from common.learn.drivers import DriverModel, fit_site_model

    sessions = cfg.fleet.source == "sessions"
    if option is None:
        beside = None if model is None else Path(model).parent / DRIVERS_FILE
        option = "fit" if sessions else (str(beside) if needed and beside is not None and beside.is_file() else "none")
    if option == "none":
        if needed:
            raise UserError("--drivers: the model reads a driver model's inputs (it was trained with one): give "
                            "--drivers fit or a drivers.npz")
        return None
    if option == "fit":
        if not sessions:
            raise UserError("--drivers fit: only a sessions replay (--sessions FILE) has a history to fit on; give "
                            "a drivers.npz")
        from common.model.sessions import build_replay

        history = build_replay(cfg).history
        assert history is not None
        drivers = fit_site_model(cfg, history, 0.0, *((targets,) if targets else ()))
        if drivers is None:
            if needed:
                raise UserError(f"--drivers fit: too few stays of {cfg.fleet.sessions_file} left before "
                                f"{cfg.fleet.sessions_start} to fit a driver model the model needs; start later "
                                "or give a drivers.npz")
            err.print(f"note: no driver model: too few stays left before {cfg.fleet.sessions_start}")
        return drivers
    return DriverModel.load(option)


def policy_help() -> str:
    """The --policy help: every policy by name, from the registry (one list, never a copy)."""
    from common.control.registry import policy_names

    return f"A policy by name: {', '.join(policy_names())} (fqi from --model)."
