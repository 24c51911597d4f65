"""Every policy on the same held-out days: the table, the JSON and the paper's figures on our model.

**Days.** An evaluation of `days` days runs `days + 1` days from the epoch with the evaluation
config (its seed gives the fleet, its trips and the weather): day 0 is a warm-up, as in
`common.training.evaluate`, and days 1…`days` are reported. Every policy runs in its own
`FleetSim` over the same horizon, and both oracles are solved over the same `days + 1` days.

**Held out.** The evaluation seed must differ from the training seed, so that the evaluated fleet
and days were never seen in training. The rule the tools apply: `evfleet evaluate` refuses a model
whose recorded config digest equals the evaluation config's (same config, same seed), and warns
when the evaluation seed equals the model learner's `random_state` (which `evfleet train` sets to
the training seed). `evfleet reproduce` trains with seed s and evaluates with `s + EVAL_SEED_OFFSET`.

**Rows.** `oracle` is the continuous program (the bound on every policy: its figures are the
solver's schedule, not a simulation); `oracle_on_off_schedule` is the on/off oracle's own per-EV
schedule executed with the simulator's physics (`OracleSolution.reward_per_day`), and
`oracle_on_off` replays only its fleet counts in the simulator (`common.oracle.OraclePolicy`:
the simulator then dispatches the least-laxity EVs, not the oracle's own, which can cost a lot);
then the learned and baseline policies.

**Share of the oracle.** PV case: the policy's PV used as a share of the continuous oracle's
(Σ min(PV, P) over the reported days; ≤ 100%). Tracking cases: the policy's squared tracking error
Σ (P_ref − P)² divided by the oracle's (≥ 1×; lower is better) — "× oracle error"; left empty where
the oracle follows the reference exactly (error below `ORACLE_ERROR_FLOOR_KW2` kW² a day).

**The bound.** The continuous oracle bounds the reward of any policy over the whole horizon it
was solved on (warm-up included); `bound_violations` lists every policy above it there (a bug in
one or the other). On the reported days alone a policy could in principle beat it by having spent
more on day 0; that is reported too (`beats_oracle_on_reported_days`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.config import Case, Config
from common.oracle import OraclePolicy, OracleSolution, build_horizon, solve_oracle
from common.policy import Policy, make_policy
from common.simulator import TRACE_COLUMNS, FleetSim

WARMUP_DAYS = 1
EVAL_SEED_OFFSET = 1000
BASELINES: tuple[str, ...] = ("greedy", "uncontrolled", "latest", "random")
ORACLE_ERROR_FLOOR_KW2 = 1e-3  # per day: below this the oracle's squared error is solver noise (no ratio)
SOC_EV = 51  # the paper's EV_51 (or the last EV of a smaller fleet)


@dataclass
class PolicyRun:
    """One policy over the evaluation horizon. Per-day arrays cover the reported days only."""

    name: str
    case: Case
    reward: np.ndarray
    pv_utilisation: np.ndarray | None
    forced: np.ndarray | None  # EV-steps forced per day (None for the continuous oracle)
    misses: np.ndarray
    fleet_kw: np.ndarray  # per simulation step, reported days
    signal_kw: np.ndarray
    forced_kw: np.ndarray | None  # power of forced charging per step
    n_max_kw: np.ndarray | None  # P·n_max per step (the most the fleet could draw)
    horizon_reward: float  # warm-up included
    soc: np.ndarray | None = None  # (control steps of the reported days, n_evs), at each decision
    simulated: bool = True

    @property
    def total_reward(self) -> float:
        return float(self.reward.sum())


def run_policy(config: Config, case: Case, policy: Policy, days: int, name: str | None = None,
               record_soc: bool = True) -> PolicyRun:
    """Run `policy` for WARMUP_DAYS + `days` days in a `FleetSim`, reading per-EV SOC every control step."""
    case = Case(case)
    sim = FleetSim(config, case)
    policy.reset(config, case)
    decision = sim.reset()
    spd_c = config.time.controls_per_day
    socs: list[np.ndarray] = []
    for k in range((WARMUP_DAYS + days) * spd_c):
        if record_soc and k >= WARMUP_DAYS * spd_c:
            socs.append(sim.fleet.soc.copy())
        decision, _, _ = sim.step(policy.act(decision))
    kept = sim.days[WARMUP_DAYS:]
    trace = {c: np.concatenate([t[c] for t in sim.traces[WARMUP_DAYS:]]) for c in TRACE_COLUMNS}
    p = config.fleet.charge_power_kw
    return PolicyRun(
        name=name or policy.name, case=case,
        reward=np.array([d.reward for d in kept]),
        pv_utilisation=np.array([np.nan if d.pv_utilisation is None else d.pv_utilisation for d in kept])
        if case is Case.pv else None,
        forced=np.array([d.forced for d in kept]), misses=np.array([d.deadline_misses for d in kept]),
        fleet_kw=trace["fleet_kw"], signal_kw=trace["signal_kw"], forced_kw=trace["forced"] * p,
        n_max_kw=trace["n_max"] * p, horizon_reward=float(sum(d.reward for d in sim.days)),
        soc=np.array(socs) if record_soc else None,
    )


def _schedule_run(solution: OracleSolution, config: Config) -> PolicyRun:
    """The on/off oracle's own per-EV schedule executed with the simulator's physics (not replayed)."""
    run = oracle_run(solution, config)
    run.name = "oracle_on_off_schedule"
    return run


def oracle_run(solution: OracleSolution, config: Config) -> PolicyRun:
    """An oracle solution's own figures on the reported days (the continuous one: the bound)."""
    spd = config.time.steps_per_day
    skip = WARMUP_DAYS * spd
    per_day_miss = np.zeros(solution.days, dtype=np.int64)
    for m in solution.misses:
        per_day_miss[min(m.departure_step // spd, solution.days - 1)] += 1
    pv = None
    if solution.case is Case.pv and solution.pv_utilisation_per_day is not None:
        pv = np.asarray(solution.pv_utilisation_per_day, dtype=float)[WARMUP_DAYS:]
    return PolicyRun(
        name="oracle", case=solution.case, reward=np.asarray(solution.reward_per_day)[WARMUP_DAYS:], pv_utilisation=pv,
        forced=None, misses=per_day_miss[WARMUP_DAYS:], fleet_kw=solution.fleet_kw[skip:],
        signal_kw=solution.signal_kw[skip:], forced_kw=None, n_max_kw=None, horizon_reward=solution.reward,
        simulated=False,
    )


@dataclass
class PolicyRow:
    name: str
    reward_mean: float
    reward_std: float
    pv_utilisation_mean: float | None
    pv_utilisation_std: float | None
    forced_per_day: float | None
    deadline_misses: int
    share_of_oracle: float | None  # PV: used / oracle's used; tracking: error / oracle's error
    horizon_reward: float

    def as_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in self.__dict__.items()}


def _pv_used(run: PolicyRun) -> float:
    return float(np.minimum(run.signal_kw, run.fleet_kw).sum())


def share_of_oracle(run: PolicyRun, oracle: PolicyRun) -> float | None:
    """PV: Σ min(PV, P) / the oracle's. Tracking: Σ (P_ref − P)² / the oracle's (see the module doc)."""
    if run.case is Case.pv:
        o = _pv_used(oracle)
        return _pv_used(run) / o if o > 0 else None
    o = -oracle.total_reward
    # An oracle that follows the reference exactly (error at solver precision) leaves no finite ratio.
    return (-run.total_reward) / o if o > ORACLE_ERROR_FLOOR_KW2 * oracle.reward.size else None


def summarise(run: PolicyRun, oracle: PolicyRun | None) -> PolicyRow:
    pv = run.pv_utilisation
    return PolicyRow(
        name=run.name, reward_mean=float(run.reward.mean()), reward_std=float(run.reward.std()),
        pv_utilisation_mean=float(np.nanmean(pv)) if pv is not None else None,
        pv_utilisation_std=float(np.nanstd(pv)) if pv is not None else None,
        forced_per_day=float(run.forced.mean()) if run.forced is not None else None,
        deadline_misses=int(run.misses.sum()),
        share_of_oracle=share_of_oracle(run, oracle) if oracle is not None else None,
        horizon_reward=run.horizon_reward,
    )


@dataclass
class CaseEvaluation:
    case: Case
    days: int
    seed: int
    n_evs: int
    config_digest: str
    runs: dict[str, PolicyRun]
    rows: list[PolicyRow]
    oracle_on_off_gap: float | None = None  # continuous − on/off model objective, over the horizon
    oracle_seconds: float = 0.0
    bound_violations: list[str] = field(default_factory=list)
    beats_oracle_on_reported_days: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def row(self, name: str) -> PolicyRow:
        return next(r for r in self.rows if r.name == name)

    def as_dict(self) -> dict:
        return {
            "case": self.case.value, "days": self.days, "warmup_days": WARMUP_DAYS, "seed": self.seed,
            "n_evs": self.n_evs, "config_digest": self.config_digest,
            "share_of_oracle": "pv: PV used / oracle's PV used" if self.case is Case.pv
            else "tracking: squared error / oracle's squared error (lower is better)",
            "policies": [r.as_dict() for r in self.rows],
            "per_day_reward": {n: [float(x) for x in r.reward] for n, r in self.runs.items()},
            "oracle_on_off_gap": self.oracle_on_off_gap, "oracle_seconds": self.oracle_seconds,
            "bound_violations": self.bound_violations,
            "beats_oracle_on_reported_days": self.beats_oracle_on_reported_days, "notes": self.notes,
        }


def evaluate_policies(config: Config, case: Case, days: int, policies: dict[str, Policy] | None = None,
                      baselines: tuple[str, ...] = BASELINES, on_off: bool = True,
                      record_soc: bool = True) -> CaseEvaluation:
    """Both oracles, `policies` (name → policy: fqi, dqn, …) and the baselines on the same days."""
    if days < 1:
        raise ValueError("days must be at least 1")
    case = Case(case)
    horizon_days = WARMUP_DAYS + days
    h = build_horizon(config, case, horizon_days)
    cont = solve_oracle(config, case, horizon_days, horizon=h)
    runs: dict[str, PolicyRun] = {"oracle": oracle_run(cont, config)}
    gap = None
    seconds = cont.solve_seconds + cont.build_seconds
    if on_off:
        sol = solve_oracle(config, case, horizon_days, on_off=True, horizon=h)
        seconds += sol.solve_seconds + sol.build_seconds
        gap = float(cont.objective - sol.objective)
        runs["oracle_on_off_schedule"] = _schedule_run(sol, config)
        runs["oracle_on_off"] = run_policy(config, case, OraclePolicy(sol), days, "oracle_on_off", record_soc)
    for name, pol in (policies or {}).items():
        runs[name] = run_policy(config, case, pol, days, name, record_soc)
    for name in baselines:
        runs[name] = run_policy(config, case, make_policy(name), days, name, record_soc)
    oracle = runs["oracle"]
    rows = [summarise(r, oracle) for r in runs.values()]
    tol = 1e-6 * max(1.0, abs(cont.objective))
    bound = cont.objective
    violations = [n for n, r in runs.items() if n != "oracle" and r.horizon_reward > bound + tol]
    beats = [n for n, r in runs.items() if n != "oracle" and r.total_reward > oracle.total_reward + tol]
    return CaseEvaluation(case, days, config.seed, config.fleet.n_evs, config.digest(), runs, rows, gap, seconds,
                          violations, beats)


# -- output ---------------------------------------------------------------------------------------


def _fmt(x: float | None, spec: str = ",.1f") -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def format_markdown(ev: CaseEvaluation) -> str:
    pv = ev.case is Case.pv
    unit = "kW·steps (Σ min(PV, P))" if pv else "kW² (−Σ (P_ref − P)²)"
    lines = [f"### Case {ev.case.value}: {ev.days} held-out days (after {WARMUP_DAYS} warm-up day), "
             f"seed {ev.seed}, {ev.n_evs} EVs", "",
             f"Reward per day in {unit}, mean ± std over the days. Share of the oracle: "
             + ("PV used as a share of the continuous oracle's." if pv
                else "squared tracking error as a multiple of the continuous oracle's (lower is better)."), ""]
    head = ["policy", "reward / day", "PV utilisation" if pv else None, "forced EV-steps / day", "deadline misses",
            "share of oracle" if pv else "× oracle error"]
    head = [h for h in head if h is not None]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in ev.rows:
        cells = [r.name, f"{_fmt(r.reward_mean)} ± {_fmt(r.reward_std)}"]
        if pv:
            cells.append(f"{_fmt(r.pv_utilisation_mean, '.1%')} ± {_fmt(r.pv_utilisation_std, '.1%')}")
        cells += [_fmt(r.forced_per_day), str(r.deadline_misses)]
        if pv:
            cells.append(_fmt(r.share_of_oracle, ".1%"))
        elif r.share_of_oracle is not None:
            cells.append(_fmt(r.share_of_oracle, ",.1f") + "×")
        else:
            cells.append("— (oracle error ≈ 0)" if r.name != "oracle" else "1×")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    if ev.oracle_on_off_gap is not None:
        lines.append(f"On/off oracle: its model objective is {_fmt(ev.oracle_on_off_gap, ',.1f')} below the "
                     f"continuous bound over the {WARMUP_DAYS + ev.days}-day horizon; oracle solve time "
                     f"{ev.oracle_seconds:.1f} s.")
    lines.append("Bound check (whole horizon, warm-up included): "
                 + ("OK, no policy above the continuous oracle." if not ev.bound_violations
                    else f"VIOLATED by {', '.join(ev.bound_violations)}."))
    lines += [f"Note: {n}" for n in ev.notes]
    return "\n".join(lines) + "\n"


def write_evaluation(ev: CaseEvaluation, out: Path, plots: bool = True) -> list[Path]:
    """results.json, results.md and the figures into `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "results.json", out / "results.md"]
    paths[0].write_text(json.dumps(ev.as_dict(), indent=2) + "\n", encoding="utf-8")
    paths[1].write_text(format_markdown(ev), encoding="utf-8")
    if plots:
        paths += plot_evaluation(ev, out)
    return paths


def plot_evaluation(ev: CaseEvaluation, out: Path, prefix: str = "") -> list[Path]:
    """The paper's Figs. 5–10 on our model: one day's fleet power per policy, one EV's SOC over three
    days, and fleet power against PV (or the reference) over three days."""
    out = Path(out)
    paths = [out / f"{prefix}power_day.png", out / f"{prefix}soc_ev.png", out / f"{prefix}three_days.png"]
    plot_power_day(ev, paths[0])
    plot_soc(ev, paths[1])
    plot_three_days(ev, paths[2])
    return paths


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_power_day(ev: CaseEvaluation, path: Path, day: int = 0) -> None:
    """Fleet power, forced power and P·n_max against the signal on reported day `day`, one panel per policy."""
    plt = _plt()
    names = list(ev.runs)
    spd = ev.runs["oracle"].fleet_kw.size // ev.days
    sl = slice(day * spd, (day + 1) * spd)
    cols = 2
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(12, 2.6 * rows), dpi=100, sharex=True, sharey=True, squeeze=False)
    hours = np.arange(spd) * 24.0 / spd
    label = "PV" if ev.case is Case.pv else "reference"
    for ax, name in zip(axes.flat, names, strict=False):
        r = ev.runs[name]
        ax.step(hours, r.signal_kw[sl], where="post", color="tab:orange", lw=2, label=label)
        ax.bar(hours, r.fleet_kw[sl], width=24.0 / spd, align="edge", color="tab:blue", alpha=0.6, label="fleet")
        if r.forced_kw is not None:
            ax.step(hours, r.forced_kw[sl], where="post", color="black", lw=1, label="forced")
        if r.n_max_kw is not None:
            ax.step(hours, r.n_max_kw[sl], where="post", color="tab:green", lw=0.8, ls=":", label="P·n_max")
        ax.set_title(f"{name}: reward {r.reward[day]:,.0f}", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(names):]:
        ax.set_visible(False)
    top = max(float(max(r.signal_kw[sl].max(), r.fleet_kw[sl].max())) for r in ev.runs.values())
    axes.flat[0].set_ylim(0, 1.15 * top if top > 0 else 1.0)  # P·n_max may run off the top: the power matters
    legend_at = next((k for k, n in enumerate(names) if ev.runs[n].simulated), 0)
    axes.flat[legend_at].legend(fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("hour of day")
        ax.set_xticks(np.arange(0, 25, 3))
    fig.suptitle(f"{ev.case.value} case, held-out day {WARMUP_DAYS + day} (seed {ev.seed}): fleet power, kW")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_soc(ev: CaseEvaluation, path: Path, ev_id: int | None = None, days: int = 3,
             names: tuple[str, ...] = ("oracle_on_off", "fqi", "dqn", "greedy", "uncontrolled", "latest")) -> None:
    """SOC of one EV over (up to) three reported days under the policies `names` that ran (the paper's
    Figs. 7 and 10)."""
    plt = _plt()
    runs = {n: ev.runs[n] for n in names if n in ev.runs and ev.runs[n].soc is not None}
    if not runs:
        runs = {n: r for n, r in ev.runs.items() if r.soc is not None}
    i = min(SOC_EV, ev.n_evs - 1) if ev_id is None else ev_id
    fig, ax = plt.subplots(figsize=(10, 4), dpi=100)
    for name, r in runs.items():
        n = min(days * (r.soc.shape[0] // ev.days), r.soc.shape[0])
        hours = np.arange(n) * 24.0 * ev.days / r.soc.shape[0]
        ax.step(hours, 100 * r.soc[:n, i], where="post", label=name, lw=1.2)
    ax.set_xlabel(f"hour from the start of held-out day {WARMUP_DAYS}")
    ax.set_ylabel("SOC, %")
    ax.set_ylim(0, 102)
    ax.set_title(f"{ev.case.value} case: SOC of EV {i} over {min(days, ev.days)} held-out days")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=4, loc="lower left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_three_days(ev: CaseEvaluation, path: Path, days: int = 3,
                    names: tuple[str, ...] = ("oracle", "fqi", "dqn", "greedy")) -> None:
    """Fleet power against PV (or the reference) over three reported days (the paper's Fig. 8)."""
    plt = _plt()
    shown = [n for n in names if n in ev.runs] or list(ev.runs)[:1]
    spd = ev.runs["oracle"].fleet_kw.size // ev.days
    n = min(days, ev.days) * spd
    hours = np.arange(n) * 24.0 / spd
    fig, axes = plt.subplots(len(shown), 1, figsize=(11, 2.4 * len(shown)), dpi=100, sharex=True, squeeze=False)
    label = "PV" if ev.case is Case.pv else "reference"
    for ax, name in zip(axes[:, 0], shown, strict=True):
        r = ev.runs[name]
        ax.fill_between(hours, r.signal_kw[:n], step="post", color="tab:orange", alpha=0.35, label=label)
        ax.step(hours, r.fleet_kw[:n], where="post", color="tab:blue", lw=1, label="fleet")
        if r.forced_kw is not None:
            ax.step(hours, r.forced_kw[:n], where="post", color="black", lw=0.8, label="forced")
        util = ""
        if r.pv_utilisation is not None:
            util = f", PV utilisation {np.nanmean(r.pv_utilisation[: min(days, ev.days)]):.1%}"
        ax.set_title(f"{name}{util}", fontsize=9)
        ax.set_ylabel("kW")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel(f"hour from the start of held-out day {WARMUP_DAYS}")
    fig.suptitle(f"{ev.case.value} case: {'PV use' if ev.case is Case.pv else 'tracking'} over "
                 f"{min(days, ev.days)} held-out days")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# -- reproduce: the paper's Tables II and III --------------------------------------------------------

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
TABLE_ROWS: tuple[tuple[str, str], ...] = (
    ("oracle", "Benchmark optimizer (continuous oracle)"), ("initial", "Initial phase (Q after day 0)"),
    ("day36", "After 36 days (Q after day 36)"), ("final", "Final performance (Q after the last day)"),
    ("greedy", "Myopic greedy (ours only)"),
)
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

    from common.fqi import FittedQIteration, FQIPolicy
    from common.training import train

    base = base or Config()
    say = log if callable(log) else (lambda msg: None)
    from common import dqn as dqn_mod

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
                "fqi": FQIPolicy(res.model.forest), "fqi_day0": FQIPolicy(res.snapshots[first].forest),
                f"fqi_day{mid}": FQIPolicy(res.snapshots[mid].forest),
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


def _spread(values: list[float], pct: bool) -> str:
    if not values:
        return "—"
    a = np.asarray(values, dtype=float)
    if pct:
        return f"{a.mean():.1%} ± {a.std():.1%}"
    return f"{_num(a.mean())} ± {_num(a.std())}"


def _num(x: float) -> str:
    """Whole numbers from 100 up, three significant digits below."""
    return f"{x:,.0f}" if abs(x) >= 100 else f"{x:.3g}"


def table_ii(data: dict) -> list[list[str]]:
    """Rows of Table II: measure, then per case ours (mean ± std over seeds) and the paper's."""
    rows = []
    mid = data["settings"]["snapshot_days"][1]
    for key, label in TABLE_ROWS:
        label = label.replace("36", str(mid)) if key == "day36" else label
        row = [label]
        for case in ("load", "ramp", "pv"):
            c = data["cases"].get(case)
            pct = case == "pv"
            row.append(_spread(c["per_seed"][key], pct) if c else "—")
            paper = PAPER_TABLE_II[case].get(key)
            row.append("—" if paper is None else (f"{paper:.1%}" if pct else f"{paper:,.0f}"))
        rows.append(row)
    return rows


def table_iii(data: dict) -> list[list[str]] | None:
    """Rows of Table III (case 0): FQI ours / paper, DQN ours / paper."""
    c = data["cases"].get("load")
    if c is None or not c.get("dqn_per_seed"):
        return None
    mid = data["settings"]["snapshot_days"][1]
    final = c["train_days"]
    labels = {"oracle": "Benchmark optimizer", "initial": "Initial phase (after day 0)",
              "day36": f"After {mid} days", "final": f"After {final} days"}
    rows = []
    for key, label in labels.items():
        dq = c["per_seed"]["oracle"] if key == "oracle" else c["dqn_per_seed"][key]
        rows.append([label, _spread(c["per_seed"][key], False), f"{PAPER_TABLE_III['fqi'][key]:,.0f}",
                     _spread(dq, False), f"{PAPER_TABLE_III['dqn'][key]:,.0f}"])
    return rows


def _md_table(head: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head), *("| " + " | ".join(r) + " |" for r in rows)]


def format_tables(data: dict) -> str:
    s = data["settings"]
    seeds = len(s["seeds"])
    days = s["train_days"]
    lines = ["# Reproduction of the paper's Tables II and III", "",
             f"{s['n_evs']} EVs; training days {days['load']} / {days['ramp']} / {days['pv']} (cases 0 / 1 / 2); "
             f"{seeds} seeds ({', '.join(map(str, s['seeds']))}); each Q-function evaluated greedily on "
             f"{s['eval_days']} held-out days ({data['eval_seed_rule']}; one warm-up day first). "
             f"Ours: mean ± std over the seeds of the mean reward per held-out day (cases 0, 1: "
             f"−Σ (P_ref − P)² in kW²) or of PV utilisation (case 2). FQI: extra-trees, {s['trees']} trees, "
             f"K = {s['iterations']}." + (" **Quick run (CI sizes): not comparable with the paper.**"
                                           if s.get("quick") else ""), "",
             "## Table II: performance of the learned behaviour", ""]
    head = ["", "Case 0 reward (ours)", "Case 0 (paper)", "Case 1 reward (ours)", "Case 1 (paper)",
            "Case 2 PV util. (ours)", "Case 2 (paper)"]
    lines += _md_table(head, table_ii(data))
    lines += ["", "## Table III: fitted Q-iteration against DQN (case 0)", ""]
    t3 = table_iii(data)
    if t3 is None:
        lines.append("DQN not run (the `drl` extra is not installed, or it was switched off).")
    else:
        lines += _md_table(["", "FQI (ours)", "FQI (paper)", "DQN (ours)", "DQN (paper)"], t3)
    lines += ["", "The paper's rewards come from its own reference curves and fleet; only the ordering and the "
              "ratios between rows are comparable, not the absolute numbers.", "",
              f"Wall time: {data['timings_s']['total']:.0f} s."]
    return "\n".join(lines) + "\n"


def write_tables(data: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "tables.json", out / "tables.md", out / "training_curves.png"]
    paths[0].write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    paths[1].write_text(format_tables(data), encoding="utf-8")
    plot_training_curves(data, paths[2])
    return paths


def plot_training_curves(data: dict, path: Path) -> None:
    """Reward per training day, FQI (and DQN, case 0) per seed: the paper's Figs. 4 and 11."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4), dpi=100)
    for ax, case in zip(axes, ("load", "ramp", "pv"), strict=True):
        c = data["cases"].get(case)
        if c is None:
            continue
        for name, curve in c["training_curves"].items():
            ax.plot(curve, lw=1, color="tab:red" if name.startswith("dqn") else "tab:blue", alpha=0.8,
                    label=name)
        ax.set_title(f"case {case}: reward per training day")
        ax.set_xlabel("day")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        if case != "pv":
            ax.set_yscale("symlog")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
