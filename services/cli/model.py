"""`evfleet model list|promote|rollback` and `evfleet history export`: an operator's hands on a site's history.

The site's SQLite file (`services/aggregator/history.py`) says which models there are, what the gate decided of
each, and who drives: `promote` and `rollback` append to who drives, and a running aggregator follows at its
next control step. `history export` writes the site's stays as a sessions file that `--sessions` reads.
"""

from __future__ import annotations

import json
from datetime import datetime
from pathlib import Path
from typing import Annotated

import typer

from services.cli.helpers import UserError, out

DbArg = Annotated[Path, typer.Argument(help="The site's SQLite file (the aggregator's OUT/site.sqlite or --store).")]


def _open(db: Path):
    from services.aggregator.history import HistoryError, connect, read_meta

    try:
        conn = connect(db, create=False)
        return conn, read_meta(conn, db)
    except HistoryError as exc:
        raise UserError(str(exc)) from None


def _driving(conn) -> tuple[int | None, int]:
    row = conn.execute("SELECT model, id FROM incumbents ORDER BY id DESC LIMIT 1").fetchone()
    return (None, 0) if row is None else (row[0], row[1])


def _model_id(text: str) -> int:
    try:
        return int(text.removeprefix("m"))
    except ValueError:
        raise UserError(f"MODEL: {text!r} is not a model id (m3, or 3; `evfleet model list` shows them)") from None


def register(app: typer.Typer) -> None:
    model_app = typer.Typer(help="A learning site's models: which there are, what the gate said, who drives.",
                            no_args_is_help=True)
    history_app = typer.Typer(help="A site's own history (its SQLite file).", no_args_is_help=True)
    app.add_typer(model_app, name="model")
    app.add_typer(history_app, name="history")

    @model_app.command("list")
    def list_models(db: DbArg, as_json: Annotated[bool, typer.Option("--json", help="JSON instead of a table.")]
                    = False) -> None:
        """Every model of the site with the gate's decision on it, and the one driving."""
        from rich.table import Table

        from services.aggregator.nightly import model_name

        conn, meta = _open(db)
        try:
            driving, _ = _driving(conn)
            zone = meta.config.time.calendar().zone
            rows = conn.execute(
                "SELECT m.id, m.night, m.created_s, m.trained_days, m.n_transitions, m.note, d.promoted, d.reason, "
                "d.figures FROM models m LEFT JOIN decisions d ON d.candidate = m.id ORDER BY m.id").fetchall()
            changes = conn.execute("SELECT time_s, model, why FROM incumbents ORDER BY id").fetchall()
        finally:
            conn.close()
        if as_json:
            typer.echo(json.dumps({
                "site": meta.site, "case": meta.case.value, "driving": model_name(driving),
                "models": [{"model": f"m{r[0]}", "night": r[1], "created_s": r[2], "trained_days": r[3],
                            "transitions": r[4], "note": r[5], "promoted": None if r[6] is None else bool(r[6]),
                            "reason": r[7], "figures": None if r[8] is None else json.loads(r[8])} for r in rows],
                "incumbents": [{"time_s": t, "model": model_name(m), "why": w} for t, m, w in changes]}, indent=2))
            return
        table = Table(title=f"site {meta.site} ({meta.case.value}): driving {model_name(driving)}")
        for col in ("model", "night", "created", "days", "transitions", "gate", ""):
            table.add_column(col)
        for mid, night, created, days, n, note, _, reason, _ in rows:
            when = datetime.fromtimestamp(created, zone).strftime("%Y-%m-%d %H:%M")
            gate = "—" if reason is None else reason
            table.add_row(f"m{mid}", str(night), when, str(days), str(n), gate + (f" [{note}]" if note else ""),
                          "◀ driving" if mid == driving else "")
        out.print(table)
        for t, m, why in changes[-5:]:
            out.print(f"  {datetime.fromtimestamp(t, zone).strftime('%Y-%m-%d %H:%M')}  {model_name(m)} drives: {why}")

    @model_app.command()
    def promote(db: DbArg, model: Annotated[str, typer.Argument(help="The model to drive (m3, or 3).")]) -> None:
        """Make a listed model drive the site (the gate is not asked: an operator's decision, written down)."""
        from common.learn.qmodel import QModel
        from common.model.config import ConfigError

        mid = _model_id(model)
        conn, meta = _open(db)
        try:
            row = conn.execute("SELECT path FROM models WHERE id = ?", (mid,)).fetchone()
            if row is None:
                raise UserError(f"MODEL: no model m{mid} in {db} (`evfleet model list {db}`)")
            try:
                QModel.load(Path(db).parent / row[0], case=meta.case)
            except ConfigError as exc:
                raise UserError(f"m{mid} cannot drive: {exc}") from None
            _set(conn, mid, "promoted by an operator")
        finally:
            conn.close()
        out.print(f"m{mid} drives site {meta.site} from its aggregator's next control step")

    @model_app.command()
    def rollback(db: DbArg) -> None:
        """Step back to the model that drove before the one driving now (greedy before the first)."""
        from services.aggregator.nightly import model_name

        conn, meta = _open(db)
        try:
            rows = conn.execute("SELECT model FROM incumbents ORDER BY id").fetchall()
            if all(r[0] is None for r in rows):  # none at all, or greedy all along
                raise UserError(f"{db}: greedy drives and nothing drove before it: nothing to roll back to")
            current = rows[-1][0]
            earlier = [r[0] for r in rows[:-1] if r[0] != current]
            back = earlier[-1] if earlier else None
            _set(conn, back, f"rollback from {model_name(current)}")
        finally:
            conn.close()
        out.print(f"site {meta.site}: {model_name(back)} drives again (was {model_name(current)})")

    @history_app.command("export")
    def export(
        db: DbArg,
        fmt: Annotated[str, typer.Option("--format", help="acn-csv (the bundled Caltech file's columns) or acn-json "
                                         "(the ACN-Data export).")] = "acn-csv",
        out_file: Annotated[Path, typer.Option("--out", help="The sessions file to write.")] = Path("sessions.csv"),
        user_id: Annotated[str, typer.Option(help="The sessions' user_id: driver (where the history knows one), ev "
                                             "(the EV id: a gateway keying EVs by id token), or none.")] = "driver",
    ) -> None:
        """Write the site's stays as a sessions file for `--sessions` (simulate, train, evaluate, up)."""
        from common.model.acn import FORMATS, write_sessions
        from services.aggregator.history import closed_stays, session_records

        if fmt not in FORMATS:
            raise UserError(f"--format: {fmt!r}: choose {', '.join(FORMATS)}")
        if user_id not in ("driver", "ev", "none"):
            raise UserError(f"--user-id: {user_id!r}: choose driver, ev or none")
        conn, meta = _open(db)
        try:
            stays = closed_stays(conn)
            still = conn.execute("SELECT COUNT(*) FROM stays WHERE unplugged_s IS NULL").fetchone()[0]
        finally:
            conn.close()
        if not stays:
            raise UserError(f"{db}: no stay has ended yet: nothing to export")
        try:
            write_sessions(out_file, session_records(stays, meta.config, meta.site, user_id), fmt)
        except OSError as exc:
            raise UserError(f"--out: cannot write {out_file}: {exc.strerror or exc}") from None
        out.print(f"wrote {len(stays)} stays of site {meta.site} to {out_file} ({fmt}; {still} still plugged, "
                  "not written)")


def _set(conn, model: int | None, why: str) -> None:
    import time

    with conn:
        conn.execute("INSERT INTO incumbents (time_s, model, why) VALUES (?, ?, ?)", (time.time(), model, why))
