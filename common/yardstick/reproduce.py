"""`evfleet reproduce`: every controller on the same held-out days, and the paper's Tables II and III, from one run.

For every case and training seed it trains evfleet's learner (`fqi`: Q = r̂ + C), the paper's
algorithm as published (`fqi_paper`: `FittedQIteration.paper()`, random forest, regrown from Q = 0
every day, uniform exploration; its Q after day 0 and day 36 as Table II's rows) and the DQN (with
the `drl` extra), then evaluates all of them with the oracles, the MPC and the baselines on the
same held-out days (seed + 1000). The tables, figures and JSON are written by
`common.yardstick.tables`; seed 0's full evaluations and figures go to `out/<case>/`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.control.policy import Policy
from common.model.config import Case, Config
from common.yardstick.run import BASELINES, EVAL_SEED_OFFSET, CaseEvaluation, evaluate_policies, measure
from common.yardstick.tables import write_evaluation, write_tables

# The paper's values (bayani-2020, Tables II and III): reward per day (cases 0, 1), PV utilisation (case 2).
PAPER_TABLE_II: dict[str, dict[str, float]] = {
    "load": {"oracle": -105.0, "initial": -5468.0, "day36": -4201.0, "final": -350.0},
    "ramp": {"oracle": -30.0, "initial": -5333.0, "day36": -3646.0, "final": -136.0},
    "pv": {"oracle": 1.0, "initial": 0.583, "day36": 0.781, "final": 0.901},
}
PAPER_TABLE_III: dict[str, dict[str, float]] = {
    "fqi": {"oracle": -105.0, "initial": -5468.0, "day36": -4201.0, "final": -350.0},
    "dqn": {"oracle": -105.0, "initial": -6568.0, "day36": -6243.0, "final": -5732.0},
}


PAPER_DAYS: dict[Case, int] = {Case.load: 75, Case.ramp: 75, Case.pv: 60}


@dataclass(frozen=True)
class ReproduceSettings:
    """What `evfleet reproduce` runs. `quick_settings()` is the CI-sized variant."""

    train_days: tuple[tuple[str, int], ...] = tuple((c.value, d) for c, d in PAPER_DAYS.items())
    seeds: tuple[int, ...] = (0, 1, 2)
    n_evs: int = 100
    eval_days: int = 7
    snapshot_days: tuple[int, int] = (0, 36)
    trees: int = 50
    iterations: int = 25
    paper: bool = True  # also train the paper's algorithm (`--exact-paper`: slow, ~20 min a case and seed)
    paper_regressor: str = "random_forest"
    paper_seeds: tuple[int, ...] | None = None  # the seeds the paper's algorithm trains on; None: every seed
    dqn: bool = True
    dqn_gradient_steps_per_day: int = 300
    figures: bool = True
    quick: bool = False

    @classmethod
    def quick_settings(cls, dqn: bool = True, paper: bool = True) -> ReproduceSettings:
        return cls(train_days=(("load", 3), ("ramp", 3), ("pv", 3)), n_evs=12, eval_days=1, snapshot_days=(0, 1),
                   trees=5, iterations=5, paper=paper, dqn=dqn, dqn_gradient_steps_per_day=20, quick=True)

    def days(self, case: Case) -> int:
        return dict(self.train_days)[case.value]

    def trains_paper(self, seed: int) -> bool:
        """Whether the paper's algorithm is trained (and evaluated) on training seed `seed`."""
        return self.paper and (self.paper_seeds is None or seed in self.paper_seeds)


class _Clock:
    """Times a step of the run into `timings[prefix/label]` and says how long it took."""

    def __init__(self, timings: dict[str, float], prefix: str, say: Callable[[str], None]) -> None:
        self.timings, self.prefix, self.say = timings, prefix, say

    @contextmanager
    def __call__(self, label: str) -> Iterator[None]:
        t0 = time.perf_counter()
        yield
        self.timings[f"{self.prefix}/{label}"] = seconds = time.perf_counter() - t0
        self.say(f"{self.prefix.replace('/', ' ')}: {label.replace('_', ' ')} in {seconds:.0f} s")


_ROW_FIELDS = ("measure", "on_off_multiple", "share_of_oracle", "vs_greedy", "forced_per_day", "misses")


def _row_figures(ev: CaseEvaluation) -> dict[str, dict[str, float | None]]:
    """Per policy of one evaluation: the figures the tables keep per seed."""
    out = {}
    for r in ev.rows:
        run = ev.runs[r.name]
        out[r.name] = {"measure": float(np.nanmean(measure(run))), "on_off_multiple": r.on_off_multiple,
                       "share_of_oracle": r.share_of_oracle, "vs_greedy": r.vs_greedy_mean,
                       "forced_per_day": r.forced_per_day, "misses": float(r.deadline_misses)}
    return out


def reproduce(settings: ReproduceSettings, base: Config | None = None, out: Path | None = None,
              log: Callable[[str], None] | None = None) -> dict:
    """Train and evaluate every case on every seed; return the tables' data (see `common.yardstick.tables`)."""
    from common.learn import dqn as dqn_mod
    from common.learn.fqi import FittedQIteration, FQIPolicy
    from common.learn.training import train

    base = base or Config()
    say = log or (lambda msg: None)
    use_dqn = settings.dqn and dqn_mod.available()
    first, mid = settings.snapshot_days
    t_all = time.perf_counter()
    cases: dict[str, dict] = {}
    timings: dict[str, float] = {}
    for case in (Case.load, Case.ramp, Case.pv):
        days = settings.days(case)
        rows: dict[str, dict[str, list]] = {}
        training_curves: dict[str, list[float]] = {}
        bounds: list[dict | None] = []  # per seed: the on/off program's optimum, MIP gap, replay loss
        for i, seed in enumerate(settings.seeds):
            cfg = base.with_overrides(seed=seed, case=case.value).with_fleet_size(settings.n_evs)
            eval_cfg = cfg.with_overrides(seed=seed + EVAL_SEED_OFFSET)
            figures = settings.figures and out is not None and i == 0
            mdir = Path(out) / "models" / case.value if out is not None else None
            policies: dict[str, Policy] = {}

            clock = _Clock(timings, f"{case.value}/seed{seed}", say)
            with clock("fqi_train"):
                ours = train(cfg, case, days, FittedQIteration(n_estimators=settings.trees,
                                                               n_iterations=settings.iterations, random_state=seed))
            training_curves[f"fqi_seed{seed}"] = [e.reward for e in ours.log]
            policies["fqi"] = FQIPolicy(ours.model.q_function())
            if figures and mdir is not None:
                ours.model.save(mdir / f"fqi_seed{seed}.npz")
            if settings.trains_paper(seed):
                learner = FittedQIteration.paper(regressor=settings.paper_regressor, n_estimators=settings.trees,
                                                 n_iterations=settings.iterations, random_state=seed)
                with clock("fqi_paper_train"):
                    paper = train(cfg, case, days, learner, snapshot_days=(first, mid))
                training_curves[f"fqi_paper_seed{seed}"] = [e.reward for e in paper.log]
                policies |= {"fqi_paper": FQIPolicy(paper.model.q_function()),
                             "fqi_paper_day0": FQIPolicy(paper.snapshots[first].q_function()),
                             f"fqi_paper_day{mid}": FQIPolicy(paper.snapshots[mid].q_function())}
                if figures and mdir is not None:
                    paper.model.save(mdir / f"fqi_paper_seed{seed}.npz")
            if use_dqn:
                with clock("dqn_train"):
                    dres = dqn_mod.train_dqn(cfg, case, days, dqn_mod.DQNSettings(
                        gradient_steps_per_day=settings.dqn_gradient_steps_per_day), snapshot_days=(first, mid))
                training_curves[f"dqn_seed{seed}"] = [e.reward for e in dres.log]
                policies |= {"dqn": dres.model.policy(), "dqn_day0": dres.snapshots[first].policy(),
                             f"dqn_day{mid}": dres.snapshots[mid].policy()}
                if figures and mdir is not None:
                    dres.model.save(mdir / f"dqn_seed{seed}")
            with clock("evaluate"):
                ev = evaluate_policies(eval_cfg, case, settings.eval_days, policies, baselines=BASELINES,
                                       on_off=True, record_soc=figures)
            if ev.bound_violations:
                raise AssertionError(f"{case.value} seed {seed}: {ev.bound_violations} beat the continuous oracle")
            if figures and out is not None:
                ev.notes.append(f"training seed {seed}, {days} training days; fqi = evfleet's learner, fqi_paper = the "
                                f"paper's (its Q after day 0 and day {mid}: fqi_paper_day0, fqi_paper_day{mid})"
                                + ("; dqn likewise" if use_dqn else ""))
                write_evaluation(ev, Path(out) / case.value)
            bounds.append(ev.on_off_bound)
            figs = _row_figures(ev)
            for name, f in figs.items():
                row = rows.setdefault(name, {k: [None] * len(settings.seeds) for k in _ROW_FIELDS})
                for k in _ROW_FIELDS:
                    row[k][i] = f[k]
            say(f"{case.value} seed {seed}: " + ", ".join(f"{n} {f['measure']:,.4g}" for n, f in figs.items()))
        cases[case.value] = {"train_days": days, "seeds": list(settings.seeds), "rows": rows,
                             "training_curves": training_curves, "on_off_bound": bounds}
    timings["total"] = time.perf_counter() - t_all
    data = {"settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in settings.__dict__.items()},
            "eval_seed_rule": f"evaluation seed = training seed + {EVAL_SEED_OFFSET}",
            "dqn_included": use_dqn, "cases": cases, "paper_table_ii": PAPER_TABLE_II,
            "paper_table_iii": PAPER_TABLE_III, "timings_s": timings}
    data["settings"]["train_days"] = dict(settings.train_days)
    if out is not None:
        write_tables(data, Path(out))
    return data
