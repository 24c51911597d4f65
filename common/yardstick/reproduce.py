"""`evfleet reproduce`: the paper's Tables II and III on our model, from one run.

Every case is trained with the paper's protocol on each seed; the Q-functions of day 0, day 36
and the last day (and the DQN's, case 0) are evaluated on held-out days (seed + 1000), and the
tables, figures and JSON are written by `common.yardstick.report`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from common.control.policy import Policy
from common.model.config import Case, Config
from common.yardstick.report import TABLE_ROWS, write_evaluation, write_tables
from common.yardstick.run import BASELINES, EVAL_SEED_OFFSET, PolicyRow, evaluate_policies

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
    """What `evfleet reproduce` runs. `quick()` is the CI-sized variant."""

    train_days: tuple[tuple[str, int], ...] = tuple((c.value, d) for c, d in PAPER_DAYS.items())
    seeds: tuple[int, ...] = (0, 1, 2)
    n_evs: int = 100
    eval_days: int = 7
    snapshot_days: tuple[int, int] = (0, 36)
    trees: int = 50
    iterations: int = 25
    dqn: bool = True
    dqn_case: str = "load"
    dqn_gradient_steps_per_day: int = 300
    figures: bool = True
    quick: bool = False

    @classmethod
    def quick_settings(cls, dqn: bool = True) -> ReproduceSettings:
        return cls(train_days=(("load", 3), ("ramp", 3), ("pv", 3)), n_evs=12, eval_days=1, snapshot_days=(0, 1),
                   trees=5, iterations=5, dqn=dqn, dqn_gradient_steps_per_day=20, quick=True)

    def days(self, case: Case) -> int:
        return dict(self.train_days)[case.value]


def _measure(row: PolicyRow, case: Case) -> float:
    return float(row.pv_utilisation_mean) if case is Case.pv else row.reward_mean


def reproduce(settings: ReproduceSettings, base: Config | None = None, out: Path | None = None,
              log: object | None = None) -> dict:
    """Train every case on every seed, evaluate the day-0 / day-36 / final Q (and the DQN's) on held-out
    days, and return the tables' data (see `format_tables`). Figures of seed 0 go to `out/<case>/`."""
    import time

    from common.learn.fqi import FittedQIteration, FQIPolicy
    from common.learn.training import train

    base = base or Config()
    say = log if callable(log) else (lambda msg: None)
    from common.learn import dqn as dqn_mod

    use_dqn = settings.dqn and dqn_mod.available()
    first, mid = settings.snapshot_days
    t_all = time.perf_counter()
    cases: dict[str, dict] = {}
    timings: dict[str, float] = {}
    for case in (Case.load, Case.ramp, Case.pv):
        days = settings.days(case)
        per_seed: dict[str, list[float]] = {k: [] for k, _ in TABLE_ROWS}
        dqn_seed: dict[str, list[float]] = {k: [] for k in ("initial", "day36", "final")}
        training_curves: dict[str, list[float]] = {}
        for seed in settings.seeds:
            cfg = base.with_overrides(seed=seed, case=case.value).with_fleet_size(settings.n_evs)
            eval_cfg = cfg.with_overrides(seed=seed + EVAL_SEED_OFFSET)
            t0 = time.perf_counter()
            learner = FittedQIteration(n_estimators=settings.trees, n_iterations=settings.iterations,
                                       random_state=seed)
            res = train(cfg, case, days, learner, snapshot_days=(first, mid))
            timings[f"{case.value}/seed{seed}/fqi_train"] = time.perf_counter() - t0
            training_curves[f"fqi_seed{seed}"] = [e.reward for e in res.log]
            say(f"{case.value} seed {seed}: FQI trained {days} days in {time.perf_counter() - t0:.0f} s")
            policies: dict[str, Policy] = {
                "fqi": FQIPolicy(res.model.q_function()), "fqi_day0": FQIPolicy(res.snapshots[first].q_function()),
                f"fqi_day{mid}": FQIPolicy(res.snapshots[mid].q_function()),
            }
            if use_dqn and case.value == settings.dqn_case:
                t0 = time.perf_counter()
                dres = dqn_mod.train_dqn(cfg, case, days, dqn_mod.DQNSettings(
                    gradient_steps_per_day=settings.dqn_gradient_steps_per_day), snapshot_days=(first, mid))
                timings[f"{case.value}/seed{seed}/dqn_train"] = time.perf_counter() - t0
                training_curves[f"dqn_seed{seed}"] = [e.reward for e in dres.log]
                say(f"{case.value} seed {seed}: DQN trained {days} days in {time.perf_counter() - t0:.0f} s")
                policies |= {"dqn": dres.model.policy(), "dqn_day0": dres.snapshots[first].policy(),
                             f"dqn_day{mid}": dres.snapshots[mid].policy()}
                if out is not None and seed == settings.seeds[0]:
                    dres.model.save(Path(out) / "models" / case.value / f"dqn_seed{seed}")
            if out is not None and seed == settings.seeds[0]:
                mdir = Path(out) / "models" / case.value
                res.model.save(mdir / f"fqi_seed{seed}.npz")
                for d, snap in res.snapshots.items():
                    snap.save(mdir / f"fqi_seed{seed}_day{d:03d}.npz")
            full = settings.figures and out is not None and seed == settings.seeds[0]
            t0 = time.perf_counter()
            ev = evaluate_policies(eval_cfg, case, settings.eval_days, policies,
                                   baselines=BASELINES if full else ("greedy",), on_off=full, record_soc=full)
            timings[f"{case.value}/seed{seed}/evaluate"] = time.perf_counter() - t0
            if ev.bound_violations:
                raise AssertionError(f"{case.value} seed {seed}: {ev.bound_violations} beat the continuous oracle")
            if full:
                ev.notes.append(f"training seed {seed}, {days} training days; fqi = Q after the last day, fqi_day0 / "
                                f"fqi_day{mid} the snapshots" + ("; dqn likewise" if "dqn" in policies else ""))
                write_evaluation(ev, Path(out) / case.value)
            m = {r.name: _measure(r, case) for r in ev.rows}
            for key, name in (("oracle", "oracle"), ("initial", "fqi_day0"), ("day36", f"fqi_day{mid}"),
                              ("final", "fqi"), ("greedy", "greedy")):
                per_seed[key].append(m[name])
            if "dqn" in m:
                for key, name in (("initial", "dqn_day0"), ("day36", f"dqn_day{mid}"), ("final", "dqn")):
                    dqn_seed[key].append(m[name])
            say(f"{case.value} seed {seed}: evaluated in {time.perf_counter() - t0:.0f} s: "
                + ", ".join(f"{k} {v:,.4g}" for k, v in m.items()))
        cases[case.value] = {"train_days": days, "per_seed": per_seed,
                             "dqn_per_seed": dqn_seed if any(dqn_seed.values()) else None,
                             "training_curves": training_curves}
    timings["total"] = time.perf_counter() - t_all
    data = {"settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in settings.__dict__.items()},
            "eval_seed_rule": f"evaluation seed = training seed + {EVAL_SEED_OFFSET}",
            "dqn_included": use_dqn, "cases": cases, "paper_table_ii": PAPER_TABLE_II,
            "paper_table_iii": PAPER_TABLE_III, "timings_s": timings}
    data["settings"]["train_days"] = dict(settings.train_days)
    if out is not None:
        write_tables(data, Path(out))
    return data
