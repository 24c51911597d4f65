"""The in-process commands: `config`, `simulate`, `calibrate`, `train`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from pydantic import BaseModel, ConfigDict, Field
from rich.table import Table

from common.model.config import Case, ConfigError
from services.cli.helpers import (
    DRIVERS_FILE,
    ConfigOpt,
    DriversOpt,
    SessionsOpt,
    StartOpt,
    UserError,
    check_out_dir,
    err,
    load_cli_config,
    note_sessions,
    out,
    policy_help,
    print_day_table,
    print_drivers_table,
    progress,
    replay_days,
    resolve_drivers,
    validated,
)


def model_reads_drivers(policy: object) -> bool:
    """Whether a policy's Q-function reads the driver model's inputs (it was trained with one)."""
    from common.control.beliefs import DRIVER_FEATURES

    q = getattr(policy, "q", None)
    return any(f in DRIVER_FEATURES for f in getattr(q, "features", ()))


class SimulateOptions(BaseModel):
    """The validated options of `evfleet simulate`."""

    model_config = ConfigDict(extra="forbid")

    case: Case
    policy: str
    days: int = Field(ge=1, le=3650)
    seed: int | None = Field(default=None, ge=0)
    evs: int | None = Field(default=None, gt=0, le=1_000_000)
    out: Path


DEFAULT_TRAIN_DAYS = {Case.load: 75, Case.ramp: 75, Case.pv: 60}


class TrainOptions(BaseModel):
    """The validated options of `evfleet train`."""

    model_config = ConfigDict(extra="forbid")

    case: Case
    days: int | None = Field(default=None, ge=1, le=3650)
    seed: int | None = Field(default=None, ge=0)
    evs: int | None = Field(default=None, gt=0, le=1_000_000)
    regressor: str = Field(pattern="^(extra_trees|random_forest)$")
    trees: int = Field(ge=1, le=1000)
    iterations: int = Field(ge=1, le=1000)
    gamma: float = Field(ge=0, lt=1)
    out: Path


def config_cmd(config: ConfigOpt = None) -> None:
    """Print the effective configuration (defaults overridden by --config) as JSON."""
    out.print_json(json.dumps(load_cli_config(config).model_dump(mode="json")))


def simulate(
    case: Annotated[Case, typer.Option(help="Objective: load following, ramp service or PV.")] = Case.load,
    policy: Annotated[str, typer.Option(help=policy_help())] = "greedy",
    model: Annotated[Path | None, typer.Option(help="A model from `evfleet train` (implies --policy fqi).")] = None,
    days: Annotated[int | None, typer.Option(help="Days to simulate (default 3; a sessions replay: the "
                                             "file's days from --start).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of every random stream (default: the config's).")] = None,
    evs: Annotated[int | None, typer.Option(help="Fleet size (default: the config's, 100).")] = None,
    out_dir: Annotated[Path, typer.Option("--out", help="Directory for summary.json, trace.csv, the PNG.")] = Path(
        "out/simulate"
    ),
    sessions: SessionsOpt = None,
    start: StartOpt = None,
    drivers: DriversOpt = None,
    config: ConfigOpt = None,
) -> None:
    """Simulate DAYS days of a case under a policy, in process; write the results to --out."""
    from common.control.registry import resolve_policy
    from common.model.sessions import SessionFleet, make_fleet
    from common.sim.results import plot_last_day, write_summary, write_trace
    from common.sim.sessions_files import attach_sessions, plot_week, write_sessions_files
    from common.sim.simulator import simulate as run

    if model is not None and policy == "greedy":
        policy = "fqi"
    cfg = load_cli_config(config, seed, case, evs, sessions, start)
    opts = validated(SimulateOptions, case=case, policy=policy, days=replay_days(cfg, days, 3), seed=seed,
                     evs=evs, out=out_dir)
    check_out_dir(opts.out)
    note_sessions(cfg)
    try:
        pol = resolve_policy(opts.policy, cfg, opts.case, model)
    except ValueError as exc:  # a ModelError is a ConfigError: one line from main()
        if isinstance(exc, ConfigError):
            raise
        raise UserError(f"--policy: {exc}") from None
    reads = model_reads_drivers(pol)  # baselines plan with the declared departures unless --drivers says
    driver_model = resolve_drivers(drivers if drivers is not None or reads else "none", cfg, model, needed=reads)
    fleet = make_fleet(cfg)
    with progress() as bar:
        task = bar.add_task(f"{opts.case.value}/{opts.policy}", total=opts.days)
        result = run(cfg, pol, opts.days, opts.case, on_day_end=lambda _d: bar.advance(task), fleet=fleet,
                     drivers=driver_model)
    write_summary(result, cfg, opts.out / "summary.json")
    write_trace(result, opts.out / "trace.csv")
    plot_last_day(result, opts.out / "power_last_day.png")
    print_day_table(result)
    written = [opts.out / "summary.json", opts.out / "trace.csv", opts.out / "power_last_day.png"]
    if isinstance(fleet, SessionFleet):  # the real-driver figures, from the replay's truth
        block = write_sessions_files(fleet, cfg, opts.days, opts.out)
        attach_sessions(opts.out / "summary.json", block)
        plot_week(result.trace, block, cfg, opts.out / "week.png", f"{opts.case.value}/{result.policy}")
        print_drivers_table({result.policy: block})
        written += [opts.out / "sessions.csv", opts.out / "sessions.json", opts.out / "week.png"]
    out.print(f"wrote {', '.join(str(p) for p in written)}")


def calibrate(
    days: Annotated[int, typer.Option(min=2, help="Days to simulate (day 0 is skipped).")] = 14,
    out_dir: Annotated[Path, typer.Option("--out", help="Directory for calibration.json and .png.")] = Path(
        "out/calibration"
    ),
    sessions: Annotated[Path | None, typer.Option(
        "--sessions", help="Real sessions to compare with (ACN-Data CSV(.gz) or JSON; default: the bundled "
                           "Caltech file).")] = None,
    fit: Annotated[bool, typer.Option("--fit", help="Fit the commute's workplace times and a declared-vs-real "
                                      "departure error to the sessions; write commute_fit.toml.")] = False,
    config: ConfigOpt = None,
) -> None:
    """Measure the commute model (energy, plug-in shares, SOC drop, PV) against real sessions (Caltech ACN)."""
    from common.yardstick.calibration import calibrate as measure
    from common.yardstick.calibration import fit_commute, format_calibration, format_fit, plot_calibration

    check_out_dir(out_dir)
    cfg = load_cli_config(config)
    if cfg.fleet.source == "sessions":
        raise UserError("--config: calibrate measures the commute model; leave fleet.source at 'commute'")
    if sessions is not None:
        from common.model.sessions import load_sessions

        err.print(load_sessions(sessions).report_line(), markup=False, highlight=False, soft_wrap=True)
    with progress() as bar:
        task = bar.add_task("calibrating: simulated days", total=days)
        report = measure(cfg, days=days, on_day=lambda n: bar.update(task, completed=n), caltech_path=sessions)
    (out_dir / "calibration.json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    plot_calibration(report, out_dir / "calibration.png")
    out.print(format_calibration(report), soft_wrap=True, markup=False, highlight=False)
    written = [out_dir / "calibration.json", out_dir / "calibration.png"]
    if fit:
        result = fit_commute(cfg, sessions)
        fitted = measure(result["config"], days=days, caltech_path=sessions)
        (out_dir / "commute_fit.toml").write_text(result["snippet"], encoding="utf-8")
        (out_dir / "fit.json").write_text(json.dumps(
            {k: v for k, v in result.items() if k != "config"} | {"fitted_model_work": fitted["work"]["model"]},
            indent=2, sort_keys=True) + "\n", encoding="utf-8")
        out.print(format_fit(result, fitted), soft_wrap=True, markup=False, highlight=False)
        written += [out_dir / "commute_fit.toml", out_dir / "fit.json"]
    out.print(f"wrote {', '.join(str(p) for p in written)}")


def train(
    case: Annotated[Case, typer.Option(help="Objective: load following, ramp service or PV.")] = Case.load,
    days: Annotated[int | None, typer.Option(help="Training days (default 75 / 75 / 60 by case).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of every random stream (default: the config's).")] = None,
    evs: Annotated[int | None, typer.Option(help="Fleet size (default: the config's, 100).")] = None,
    regressor: Annotated[str | None, typer.Option(help="extra_trees or random_forest (default: extra_trees; "
                                                  "random_forest with --exact-paper, as the paper).")] = None,
    trees: Annotated[int, typer.Option(help="Trees in the ensemble.")] = 50,
    iterations: Annotated[int, typer.Option(help="K, Q-iterations per day.")] = 25,
    gamma: Annotated[float, typer.Option(help="Discount factor.")] = 0.95,
    exact_paper: Annotated[bool, typer.Option("--exact-paper", help="The paper's algorithm as published: Q "
                                              "itself on the paper's state, regrown K times a day from Q=0, "
                                              "exploring uniformly (slow).")] = False,
    out_dir: Annotated[Path, typer.Option(
        "--out", help="Directory for model.npz, training_log.csv, the PNG.")] = Path("out/train"),
    sessions: SessionsOpt = None,
    start: StartOpt = None,
    drivers: Annotated[bool | None, typer.Option(
        "--drivers/--no-drivers", help="A sessions replay (default on): also fit the site's driver model "
        "(drivers.npz) and train the learner planning with it (model.npz), beside the one planning with the "
        "declared departures (declared/model.npz).")] = None,
    config: ConfigOpt = None,
) -> None:
    """Train a fitted-Q-iteration policy (the paper's Algorithm 1) and save it, its log and Fig. 4."""
    from common.learn.fqi import FittedQIteration
    from common.learn.training import train as run_training
    from common.learn.training import write_training_outputs

    regressor = regressor or ("random_forest" if exact_paper else "extra_trees")
    opts = validated(TrainOptions, case=case, days=days, seed=seed, evs=evs, regressor=regressor, trees=trees,
                      iterations=iterations, gamma=gamma, out=out_dir)
    check_out_dir(opts.out)
    cfg = load_cli_config(config, opts.seed, opts.case, opts.evs, sessions, start)
    note_sessions(cfg)
    n_days = replay_days(cfg, opts.days, DEFAULT_TRAIN_DAYS[opts.case])
    params = dict(regressor=opts.regressor, n_estimators=opts.trees, gamma=opts.gamma,
                  n_iterations=opts.iterations, random_state=cfg.seed)
    if exact_paper and drivers:
        raise UserError("--exact-paper: the paper's learner reads the paper's state only; drop --drivers")
    predictor, site_model = _site_drivers(cfg, n_days, drivers if drivers is not None or exact_paper else None,
                                          default=not exact_paper)

    def learn(drivers_in: object, label: str) -> object:
        learner = (FittedQIteration.paper(**params) if exact_paper
                   else FittedQIteration(**params, driver_features=drivers_in is not None))
        with progress() as bar:
            task = bar.add_task(f"training {opts.case.value}{label}", total=n_days)

            def on_day(entry: object) -> None:
                c = getattr(entry, "convergence", None)
                conv = "—" if c is None else f"{c:.1e}"
                bar.update(task, advance=1, description=(
                    f"training {opts.case.value}{label}: day {entry.day} "  # type: ignore[attr-defined]
                    f"reward {entry.reward:,.0f} ε {entry.epsilon:.2f} C {conv}"))  # type: ignore[attr-defined]

            return run_training(cfg, opts.case, n_days, learner, snapshot_days=(0, 36), on_day=on_day,
                                drivers=drivers_in)  # type: ignore[arg-type]

    result = learn(predictor, " with the driver model" if predictor is not None else "")
    paths = write_training_outputs(result, opts.out)  # type: ignore[arg-type]
    if predictor is not None:
        assert site_model is not None
        paths.append(site_model.save(opts.out / DRIVERS_FILE))
        declared = learn(None, " on declared departures")
        paths += write_training_outputs(declared, opts.out / "declared")  # type: ignore[arg-type]
    kind = f"the paper's FQI ({opts.regressor})" if exact_paper else f"evfleet's FQI ({opts.regressor})"
    _print_training(result, f"training {opts.case.value}: {n_days} days, {kind}")  # type: ignore[arg-type]
    total_fit = sum(e.fit_seconds for e in result.log)
    out.print(f"fit time {total_fit:.1f} s in all; wrote {', '.join(str(p) for p in paths)}")


def register(app: typer.Typer) -> None:
    """Add the in-process commands to `app`."""
    app.command("config")(config_cmd)
    app.command()(simulate)
    app.command()(calibrate)
    app.command()(train)


def _site_drivers(cfg, n_days: int, asked: bool | None, default: bool = True) -> tuple[object, object]:
    """`train`'s driver model (docs/design.md §9.7): (the cross-fitted one the learner trains with, the site's
    fitted on every stay that had left by the end of the training days), or (None, None). `asked`: --drivers or
    --no-drivers (None: `default` for a sessions replay, which needs enough stays; a note when it has not)."""
    from common.learn.drivers import CrossFitted, fit_site_model

    sessions_run = cfg.fleet.source == "sessions"
    if asked and not sessions_run:
        raise UserError("--drivers: only a sessions replay (--sessions FILE) has drivers to learn from")
    if not (sessions_run and (default if asked is None else asked)):
        return None, None
    from common.model.sessions import build_replay

    history = build_replay(cfg).history
    assert history is not None
    with progress() as bar:
        bar.add_task("fitting the driver model", total=None)
        try:
            predictor = CrossFitted(cfg, history, n_days)
            site_model = fit_site_model(cfg, history, float(cfg.time.calendar().day_start_min(n_days)))
            if site_model is None:
                raise ValueError("too few stays to fit a driver model on this replay")
        except ValueError as exc:
            if asked:  # asked for: refused; by default the learner plans with the declared departures
                raise UserError(f"--drivers: {exc} (train with --no-drivers)") from None
            err.print(f"note: no driver model: {exc}; training on the declared departures only")
            return None, None
    return predictor, site_model


def _print_training(result, title: str) -> None:
    """A training run's days as a table."""
    table = Table(title=title)
    for c in ("day", "ε", "reward", "PV util", "forced", "misses", "C_d^K", "fit s"):
        table.add_column(c, justify="right")
    for e in result.log:
        util = "—" if e.pv_utilisation is None else f"{e.pv_utilisation:.1%}"
        conv = "—" if e.convergence is None else f"{e.convergence:.1e}"
        table.add_row(str(e.day), f"{e.epsilon:.2f}", f"{e.reward:,.1f}", util, str(e.forced),
                      str(e.deadline_misses), conv, f"{e.fit_seconds:.2f}")
    out.print(table)
