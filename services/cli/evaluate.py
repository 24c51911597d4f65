"""The `evfleet evaluate` and `evfleet reproduce` commands; registered onto the main app."""

import dataclasses
from pathlib import Path
from typing import Annotated

import typer
from pydantic import BaseModel, ConfigDict, Field

from common.model.config import Case, load_config
from services.cli.helpers import (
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
    progress,
    resolve_drivers,
    validated,
)


class EvaluateOptions(BaseModel):
    """The validated options of `evfleet evaluate`."""

    model_config = ConfigDict(extra="forbid")

    case: Case
    days: int = Field(ge=1, le=365)
    seed: int | None = Field(default=None, ge=0)
    evs: int | None = Field(default=None, gt=0, le=100_000)
    dqn_days: int = Field(ge=0, le=3650)
    out: Path


def register(app: typer.Typer) -> None:
    """Add the evaluation commands to `app`."""

    @app.command()
    def evaluate(
        case: Annotated[Case, typer.Option(help="Objective: load following, ramp service or PV.")] = Case.load,
        model: Annotated[Path | None, typer.Option(help="An FQI model from `evfleet train` (policy fqi).")] = None,
        days: Annotated[int, typer.Option(help="Held-out days to report (after one warm-up day).")] = 7,
        seed: Annotated[int | None, typer.Option(help="Evaluation seed; must differ from the training seed "
                                                 "(default: the model's training seed + 1000).")] = None,
        evs: Annotated[int | None, typer.Option(help="Fleet size (default: the config's, 100).")] = None,
        dqn: Annotated[Path | None, typer.Option(help="A DQN saved by evfleet (dqn.zip or its directory); "
                                                 "loaded weights-only, never unpickled.")] = None,
        dqn_days: Annotated[int, typer.Option(help="Train a DQN alongside for this many days on the training "
                                              "seed (0: none).")] = 0,
        on_off: Annotated[bool, typer.Option("--on-off/--no-on-off", help="Also solve the on/off oracle.")] = True,
        out_dir: Annotated[Path, typer.Option("--out", help="Directory for results.json, results.md, the PNGs.")] = (
            Path("out/evaluate")
        ),
        sessions: SessionsOpt = None,
        start: StartOpt = None,
        drivers: DriversOpt = None,
        config: ConfigOpt = None,
    ) -> None:
        """Every policy (the continuous and on/off oracles, fqi, dqn, mpc, greedy, uncontrolled, latest, random; on a
        sessions replay each also with the driver model) on the same held-out days."""
        from common.control.policy import Policy
        from common.learn import dqn as dqn_mod
        from common.learn.fqi import FQIPolicy
        from common.learn.qmodel import QModel
        from common.yardstick.run import EVAL_SEED_OFFSET, WITH_DRIVERS, evaluate_policies
        from common.yardstick.tables import format_markdown, write_evaluation

        opts = validated(EvaluateOptions, case=case, days=days, seed=seed, evs=evs, dqn_days=dqn_days, out=out_dir)
        check_out_dir(opts.out)
        base = load_cli_config(config, None, opts.case, opts.evs, sessions, start)
        note_sessions(base)
        policies: dict[str, Policy] = {}
        driver_policies: dict[str, Policy] = {}
        train_seed: int | None = None
        qmodel = None
        if model is not None:
            qmodel = QModel.load(model, case=opts.case)
            rs = qmodel.learner.get("random_state")
            train_seed = int(rs) if isinstance(rs, int) else None
            if qmodel.reads_drivers:
                driver_policies[f"fqi{WITH_DRIVERS}"] = FQIPolicy(qmodel.q_function(), epsilon=0.0)
                declared = Path(model).parent / "declared" / Path(model).name  # what `train --sessions` writes
                if declared.is_file():
                    policies["fqi"] = FQIPolicy(QModel.load(declared, case=opts.case).q_function(), epsilon=0.0)
            else:
                policies["fqi"] = FQIPolicy(qmodel.q_function(), epsilon=0.0)
        origin = train_seed if train_seed is not None else base.seed
        eval_seed = opts.seed if opts.seed is not None else origin + EVAL_SEED_OFFSET
        cfg = base.with_overrides(seed=eval_seed)
        if qmodel is not None and qmodel.config_digest == cfg.digest():
            raise UserError(f"--seed: the model {model} was trained on exactly this configuration and seed "
                            f"({eval_seed}); evaluate on held-out days with another --seed")
        if train_seed is not None and train_seed == eval_seed and cfg.fleet.source != "sessions":
            # The seed draws the EVs and their trips (whatever the fleet size): these would be the trained-on ones.
            raise UserError(f"--seed: evaluation seed {eval_seed} equals the model's training seed, so the drivers are "
                            f"the ones it trained on (at any --evs); pass another --seed (default: training seed + "
                            f"{EVAL_SEED_OFFSET})")
        driver_model = resolve_drivers(drivers, cfg, model, needed=qmodel is not None and qmodel.reads_drivers)
        if (dqn is not None or opts.dqn_days) and not dqn_mod.available():
            raise UserError(f"--dqn/--dqn-days: {dqn_mod.INSTALL_HINT}")
        if dqn is not None:
            dmodel = dqn_mod.load_dqn(dqn, cfg, opts.case)
            if dmodel.config_digest == cfg.digest():
                raise UserError(f"--seed: the DQN {dqn} was trained on exactly this configuration and seed "
                                f"({eval_seed}); evaluate on held-out days with another --seed")
            policies["dqn"] = dmodel.policy()
        elif opts.dqn_days:
            tseed = train_seed if train_seed is not None else base.seed
            if tseed == eval_seed:
                raise UserError("--dqn-days: the DQN's training seed equals the evaluation seed; pass another --seed")
            with progress() as bar:
                task = bar.add_task("training DQN", total=opts.dqn_days)
                res = dqn_mod.train_dqn(cfg.with_overrides(seed=tseed), opts.case, opts.dqn_days,
                                        on_day=lambda _e: bar.advance(task))
            path = res.model.save(opts.out / "dqn")
            out.print(f"DQN trained {opts.dqn_days} days on seed {tseed} in {res.seconds:.0f} s; saved {path}")
            policies["dqn"] = res.model.policy()
        with progress() as bar:
            task = bar.add_task(f"evaluating {opts.case.value}", total=None)

            def on_progress(label: str, done: int, total: int) -> None:
                bar.update(task, completed=done, total=total, description=f"evaluating {opts.case.value}: {label}")

            from common.yardstick.oracle import OracleError

            try:
                ev = evaluate_policies(cfg, opts.case, opts.days, policies, on_off=on_off, on_progress=on_progress,
                                       drivers=driver_model, driver_policies=driver_policies)
            except OracleError as exc:  # e.g. targets a site's power limit cannot meet: said, not a traceback
                raise UserError(f"the oracle: {exc}") from None
        if driver_model is not None and cfg.fleet.source == "sessions":
            from common.yardstick.run import WARMUP_DAYS
            from common.yardstick.sessions import driver_calibration

            ev.driver_calibration = driver_calibration(cfg, driver_model, WARMUP_DAYS, WARMUP_DAYS + opts.days)
        if train_seed is not None:
            ev.notes.append(f"fqi model {model} (trained {qmodel.trained_days} days, seed {train_seed})")
        paths = write_evaluation(ev, opts.out)
        out.print(format_markdown(ev), markup=False, highlight=False, soft_wrap=True)
        out.print(f"wrote {', '.join(str(p) for p in paths)}")

    @app.command()
    def reproduce(
        out_dir: Annotated[Path, typer.Option("--out", help="Directory for tables.md, tables.json, figures.")] = (
            Path("out/reproduce")
        ),
        quick: Annotated[bool, typer.Option("--quick", help="CI sizes: 3 days, 12 EVs, small ensembles.")] = False,
        dqn: Annotated[bool, typer.Option("--dqn/--no-dqn", help="Train the DQN (needs the drl extra; skipped "
                                          "when absent).")] = True,
        paper: Annotated[bool, typer.Option("--paper/--no-paper", help="Train the paper's algorithm as published "
                                            "(--exact-paper: about 20 minutes a case and seed).")] = True,
        paper_seeds: Annotated[list[int] | None, typer.Option(
            "--paper-seeds", help="Train the paper's algorithm on these of the seeds only (repeat the option; "
            "default every seed).")] = None,
        config: ConfigOpt = None,
    ) -> None:
        """Every controller on the same held-out days (3 seeds, 3 cases), and the paper's Tables II and III."""
        from common.learn import dqn as dqn_mod
        from common.yardstick.reproduce import ReproduceSettings
        from common.yardstick.reproduce import reproduce as run_reproduce
        from common.yardstick.tables import format_tables

        settings = ReproduceSettings.quick_settings(dqn=dqn, paper=paper) if quick else ReproduceSettings(
            dqn=dqn, paper=paper)
        if paper_seeds:
            unknown = sorted(set(paper_seeds) - set(settings.seeds))
            if unknown:
                raise typer.BadParameter(f"{', '.join(map(str, unknown))} not among the run's seeds "
                                         f"({', '.join(map(str, settings.seeds))})", param_hint="--paper-seeds")
            settings = dataclasses.replace(settings, paper_seeds=tuple(sorted(set(paper_seeds))))
        check_out_dir(out_dir)
        base = load_config(config)
        if base.fleet.source == "sessions":
            raise UserError("--config: reproduce runs the paper's commute fleet; evaluate a sessions replay with "
                            "`evfleet evaluate --sessions FILE`")
        if dqn and not dqn_mod.available():  # once the request stands; no markup (it ate `[drl]`), one line
            err.print(f"note: DQN left out: {dqn_mod.INSTALL_HINT}", markup=False, soft_wrap=True)
        data = run_reproduce(settings, load_cli_config(config), out_dir, log=lambda m: err.print(m, markup=False))
        out.print(format_tables(data), markup=False, highlight=False, soft_wrap=True)
        out.print(f"wrote {out_dir / 'tables.md'}, {out_dir / 'tables.json'} and the figures")
