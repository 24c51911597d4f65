"""The aggregator command's site glue: its clock, its history, `--live --learn` (services/aggregator/autonomy.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from services.cli.helpers import UserError

ClockSpeedOpt = Annotated[float, typer.Option(
    "--clock-speed", min=0.001, max=1e6, help="--live: the site's clock runs this many times faster than the wall "
    "(a simulated site; its stations get the same --clock-speed and --clock-origin). 1: the real clock.")]
ClockOriginOpt = Annotated[float | None, typer.Option(
    "--clock-origin", help="--clock-speed: the wall instant (epoch s) at which the site's clock reads the config's "
    "epoch (default: when the command starts).")]


def site_clock(config, speed: float, origin: float | None):
    """The site's clock of `--clock-speed` / `--clock-origin`: the real one unless either is given."""
    from services.clock import SiteClock

    if speed == 1.0 and origin is None:
        return SiteClock()
    return SiteClock(speed, origin, config.time.local_epoch().timestamp())


def site_db(store: Path | None, out_dir: Path | None) -> Path | None:
    """The site's SQLite file: `--store`, else `OUT/site.sqlite`, else none."""
    from services.aggregator.history import SITE_DB

    return store if store is not None else (out_dir / SITE_DB if out_dir is not None else None)


def open_site(db: Path, site: str, cfg, case, learn: dict | None = None, log=None):
    """The live aggregator's history (`SiteLog`) or, with `learn` (the learning settings), `SiteLearning`."""
    from services.aggregator.autonomy import SiteLearning, SiteLog
    from services.aggregator.history import HistoryError
    from services.aggregator.learn import StoreError

    log = log or (lambda m: typer.echo(f"aggregator: {m}", err=True))
    try:
        if learn is None:
            return SiteLog(db, site, cfg, case, log=log)
        from common.learn.fqi import REGRESSORS, FittedQIteration

        if learn["regressor"] not in REGRESSORS:
            raise UserError(f"--regressor: choose one of {', '.join(REGRESSORS)}")
        learner = FittedQIteration(regressor=learn["regressor"], n_estimators=learn["trees"], gamma=learn["gamma"],
                                   n_iterations=learn["iterations"], random_state=cfg.seed,
                                   driver_features=learn["drivers"] is not None)
        return SiteLearning(db, site, cfg, case, learner, learn["explore"], learn["gate_days"], learn["drivers"],
                            frozenset(learn["bad_nights"]), log=log)
    except (HistoryError, StoreError) as exc:
        raise UserError(f"--store: {exc}") from None


def remove_history(out_dir: Path) -> None:
    """`up` without --learn runs from day 0 again: the site history of an earlier run in OUT goes (as its
    summary.json is overwritten)."""
    from services.aggregator.history import SITE_DB

    for suffix in ("", "-wal", "-shm"):
        (out_dir / (SITE_DB + suffix)).unlink(missing_ok=True)
