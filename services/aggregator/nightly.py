"""The night's work of a learning site (docs/services.md, "The site learns by itself"), as a process of its own.

    python -m services.aggregator.nightly SITE_DB --day D [--gate-days K] [--bad]

`aggregator --live --learn` starts it at the end of each local day; it reads the site's history, and writes
back only at the end, in one transaction:

1. **Refit** the Q-function on every transition recorded (the learner of the site's `meta.learner`), and,
   where the site plans with a driver model, the driver model on every stay that had ended (the stays as a
   sessions table, `common.learn.drivers.fit_site_model`).
2. **Gate** (`common.yardstick.gate`): replay the last K recorded days up to day D — the recorded stays as a
   sessions file, the recorded curve and PV — under the candidate, the incumbent and greedy.
3. **Write down** the candidate (its files under `<site db>-models/`), the decision with its figures, and, when
   promoted, the new incumbent (the running aggregator picks it up at its next control step).

A process, not a thread: a refit and three replays hold the interpreter for seconds, which would make control
steps late; here they share nothing with the control loop but the file and the CPU (at a lower priority, on
one thread). `--bad` is a drill (and the tests'): a night of bad learning, which the gate must refuse — the
candidate learns the wrong objective (each step's delivered energy as its reward, learnt plainly rather than
as a correction to greedy): a controller that overcharges. (Shuffled rewards are not bad enough: the residual
learner stays near greedy, and on two or three replayed days such a candidate beat greedy in some runs — the
gate promoted it, rightly on its figures; docs/services.md.)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from common.learn.drivers import DriverModel, fit_site_model
from common.learn.fqi import FittedQIteration, FQIPolicy
from common.learn.qmodel import QModel
from common.learn.training import OnlineTrainer
from common.model.acn import write_sessions
from common.model.config import Config, parse_config
from common.model.recorded import RecordedSignals
from common.model.sessions import resolve_sessions
from common.yardstick.gate import Contender, Verdict, judge
from services.aggregator.history import (
    HistoryError,
    closed_stays,
    connect,
    read_meta,
    session_records,
    signal_rows,
    station_power,
)
from services.aggregator.learn import ExperienceStore

DEFAULT_GATE_DAYS = 3
BAD_NOTE = "the wrong objective (a drill)"


def models_dir(db_path: Path) -> Path:
    """Where a site's models live: beside its history, `<name>-models/`."""
    db_path = Path(db_path)
    return db_path.with_name(db_path.stem + "-models")


@dataclass(frozen=True)
class Incumbent:
    """The model driving (None: greedy), as the history says."""

    model: int | None
    path: Path | None
    drivers_path: Path | None


def incumbent(db, db_path: Path) -> Incumbent:
    row = db.execute("SELECT i.model, m.path, m.drivers_path FROM incumbents i LEFT JOIN models m ON m.id = i.model "
                     "ORDER BY i.id DESC LIMIT 1").fetchone()
    if row is None or row[0] is None:
        return Incumbent(None, None, None)
    base = Path(db_path).parent
    return Incumbent(int(row[0]), base / row[1], None if row[2] is None else base / row[2])


def model_name(model: int | None) -> str:
    return "greedy" if model is None else f"m{model}"


def replay_config(config: Config, sessions: Path, first_day_date, powers: dict[str, float],
                  plant_kwp: float | None) -> Config:
    """The site's configuration replaying `sessions` from the local midnight of `first_day_date`."""
    data = config.model_dump(mode="json")
    data["fleet"] |= {"source": "sessions", "sessions_file": str(sessions),
                      "sessions_start": first_day_date.isoformat(), "station_power_kw": powers}
    data["pv"]["plant_kwp"] = plant_kwp if plant_kwp is not None else config.pv.plant_size_kwp(max(1, len(powers)))
    return resolve_sessions(parse_config(data))


def recorded_days(db, up_to: int) -> list[int]:
    return [int(r[0]) for r in db.execute("SELECT DISTINCT day FROM steps WHERE day <= ? ORDER BY day", (up_to,))]


def run_night(db_path: Path, day: int, gate_days: int = DEFAULT_GATE_DAYS, bad: bool = False,
              log=lambda m: print(f"nightly: {m}", file=sys.stderr, flush=True)) -> tuple[int, Verdict]:
    """Refit, gate and write down night `day` (after local day `day`); the candidate's id and the verdict."""
    db_path = Path(db_path)
    db = connect(db_path, create=False)
    t0 = time.monotonic()
    try:
        meta = read_meta(db, db_path)
        config, case = meta.config, meta.case
        cal = config.time.calendar()
        # The drill: the wrong objective (the energy each step delivered: the more charging the better), learnt
        # plainly, not as a correction to greedy's prediction: a controller that overcharges.
        learner = FittedQIteration(**{**meta.learner, "n_jobs": 1, **({"residual": False} if bad else {})})
        store = ExperienceStore(db_path, meta.site, config, case, learner.feature_names(case), db=db)
        exp = store.load(until_day=day)
        if exp.n == 0:
            raise HistoryError(f"{db_path}: no transition recorded yet: nothing to learn from")
        if bad:
            exp = exp.with_rewards(exp.energies)
        days = recorded_days(db, day)
        trainer = OnlineTrainer(config, case, learner)
        report, model = trainer.fit(len(days), exp)
        log(f"night {day}: Q refit on {exp.n} transitions of {len(days)} day(s) in {report.seconds:.1f} s"
            + (" (the wrong objective: a drill)" if bad else ""))
        until_s = cal.epoch_s + cal.day_start_min(day + 1) * 60.0
        stays = closed_stays(db, until_s)
        window = days[-gate_days:]
        inc = incumbent(db, db_path)
        out = models_dir(db_path)
        out.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f"night-{day}-", dir=out))
        sessions = write_sessions(tmp / "history.csv", session_records(stays, config, meta.site))
        first = window[0] if window else day
        n_days = day - first + 1
        plant = config.pv.plant_kwp
        rcfg = replay_config(config, sessions, cal.date_of(first), station_power(stays), plant) if stays else None
        drivers = None
        if rcfg is not None and meta.plans_with_drivers:
            from common.model.sessions import build_replay

            table = build_replay(rcfg).history
            assert table is not None
            drivers = fit_site_model(rcfg, table, rcfg.time.calendar().day_start_min(n_days), ("stay_h",))
            if drivers is None and inc.drivers_path is not None:
                drivers = DriverModel.load(inc.drivers_path)  # too few stays to refit: the incumbent's goes on
        inc_contender = None
        if inc.model is not None and inc.path is not None:
            inc_model = QModel.load(inc.path, case=case)
            inc_drivers = DriverModel.load(inc.drivers_path) if inc.drivers_path is not None else None
            inc_contender = Contender(model_name(inc.model), FQIPolicy(inc_model.q_function()), inc_drivers)
        if rcfg is None or not any(s.plugged_s >= cal.epoch_s + cal.day_start_min(first) * 60.0 for s in stays):
            verdict = Verdict(False, f"refused: no stay recorded in days {first}–{day} to replay", {"days": n_days})
        else:
            start = cal.epoch_s + cal.day_start_min(first) * 60.0
            rows = signal_rows(db, start, cal.epoch_s + cal.day_start_min(day + 1) * 60.0)
            signals = RecordedSignals.from_rows(rcfg, rows, n_days)
            verdict = judge(rcfg, case, n_days, signals,
                            Contender("candidate", FQIPolicy(model.q_function()), drivers), inc_contender)
        # Write down: the files first (under temporary names), then every row in one transaction.
        with db:
            db.execute("BEGIN IMMEDIATE")
            mid = int(db.execute("SELECT COALESCE(MAX(id), 0) FROM models").fetchone()[0]) + 1
            path = out / f"m{mid}.npz"
            model.save(path)
            drivers_path = drivers.save(out / f"m{mid}-drivers.npz") if drivers is not None else None
            (tmp / "history.csv").replace(out / f"m{mid}-history.csv")
            tmp.rmdir()
            rel = lambda p: None if p is None else str(Path(p).relative_to(db_path.parent))  # noqa: E731
            note = BAD_NOTE if bad else ""
            db.execute("INSERT INTO models VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                       (mid, time.time(), day, rel(path), rel(drivers_path), len(days), exp.n, note))
            figures = dict(verdict.figures, candidate=f"m{mid}", fit_seconds=report.seconds,
                           night_seconds=time.monotonic() - t0)
            db.execute("INSERT INTO decisions (time_s, night, candidate, incumbent, promoted, reason, figures) "
                       "VALUES (?, ?, ?, ?, ?, ?, ?)",
                       (time.time(), day, mid, inc.model, int(verdict.promoted), verdict.reason,
                        json.dumps(figures, sort_keys=True)))
            if verdict.promoted:
                db.execute("INSERT INTO incumbents (time_s, model, why) VALUES (?, ?, ?)",
                           (time.time(), mid, f"gate, night {day}: {verdict.reason}"))
            db.execute("INSERT INTO nights (day, started_s, finished_s, pid, status) VALUES (?, ?, ?, ?, 'done') "
                       "ON CONFLICT(day) DO UPDATE SET finished_s = excluded.finished_s, status = 'done'",
                       (day, time.time() - (time.monotonic() - t0), time.time(), os.getpid()))
        log(f"night {day}: candidate m{mid}: {verdict.reason}")
        return mid, verdict
    finally:
        db.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.aggregator.nightly", description=__doc__.split("\n\n")[0])
    ap.add_argument("db", type=Path)
    ap.add_argument("--day", type=int, required=True)
    ap.add_argument("--gate-days", type=int, default=DEFAULT_GATE_DAYS)
    ap.add_argument("--bad", action="store_true", help="fit on the wrong objective (a drill: the gate must refuse it)")
    a = ap.parse_args(argv)
    with contextlib.suppress(OSError):
        os.nice(10)  # the control loop comes first on a busy machine
    try:
        run_night(a.db, a.day, a.gate_days, a.bad)
    except (HistoryError, ValueError) as exc:
        print(f"nightly: night {a.day} failed: {exc}", file=sys.stderr, flush=True)
        return 1
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
