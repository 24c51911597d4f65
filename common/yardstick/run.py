"""Every policy on the same held-out days: the table, the JSON and the paper's figures on our model.

**Days.** An evaluation of `days` days runs `days + 1` days from the epoch with the evaluation
config (its seed gives the fleet, its trips and the weather): day 0 is a warm-up, as in
`common.learn.training.evaluate`, and days 1…`days` are reported. Every policy runs in its own
`FleetSim` over the same horizon, and both oracles are solved over the same `days + 1` days.

**Held out.** The evaluation seed must differ from the training seed, so that the evaluated fleet
and days were never seen in training. The rule the tools apply: `evfleet evaluate` refuses a model
whose recorded config digest equals the evaluation config's (same config, same seed), and refuses
an evaluation seed equal to the model learner's `random_state` (which `evfleet train` sets to the
training seed) whatever the fleet size: the EVs' draws do not depend on it, so another `--evs` on
the training seed runs on the trained-on drivers (a sessions replay's drivers are the file's: there
the held-out days are the dates). `evfleet reproduce` trains with seed s and evaluates with
`s + EVAL_SEED_OFFSET`.

**Rows.** `oracle` is the continuous program (the bound on every policy: its figures are the
solver's schedule, not a simulation). `oracle_on_off` is the on/off program's optimum, the bound of
an on/off fleet: its own figures (`OracleSolution.model_reward_per_day`, the fleet drawing P per EV
on), with the MIP gap that proves it (`on_off_bound`). `oracle_on_off_schedule` is that program's
per-EV schedule replayed with the simulator's physics (`OracleSolution.reward_per_day`): one more
row, not a yardstick. It loses to the bound where an EV's last step to full takes less than the
full step the program counted, and no other EV is put on to make it up (`on_off_bound["replay"]`,
`OracleSolution.replay_loss`); policies that see the real draw (MPC, FQI) can beat it. Then the
learned policies and the baselines, `mpc` among them.

**Against the bounds.** PV case: the policy's PV used as a share of the continuous oracle's
(Σ min(PV, P) over the reported days; ≤ 100%). Tracking cases: the continuous oracle follows the
references almost exactly (its error is ≈ 0), so a ratio to it says nothing; the policy's squared
tracking error Σ (P_ref − P)² is given as a multiple of the on/off bound's on the reported days
("× on/off bound's error", lower is better, 1× is the bound's).

**Paired against greedy.** Every policy runs on the same days as greedy: `vs_greedy` is the mean
and std over the reported days of the per-day difference policy − greedy (reward per day in the
tracking cases, PV utilisation in the PV case); > 0 is better than greedy.

**The bound.** The continuous oracle bounds the reward of any policy over the whole horizon it
was solved on (warm-up included); `bound_violations` lists every policy above it there (a bug in
one or the other); the on/off program's own row is not a policy's (its EVs draw P through the step
that fills them, more than a battery takes) and can lie above it, its replayed schedule cannot. On the
reported days alone a policy could in principle beat it by having spent more on day 0; that is
reported too (`beats_oracle_on_reported_days`). The on/off bound is of the whole-step program, whose
EVs draw P at every step on: a simulated fleet's part-steps that fill a battery lie outside it, so it
is checked, not proved: every row above it over the horizon (the replay among them) is listed in
`above_on_off_bound` (on a small fleet it happens, see `common.yardstick.oracle`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.control.beliefs import StayPredictor
from common.control.policy import Policy
from common.control.registry import make_policy
from common.model.config import Case, Config
from common.model.recorded import RecordedSignals
from common.sim.records import TRACE_COLUMNS
from common.sim.simulator import FleetSim, control_steps
from common.yardstick.oracle import OracleSolution, solve_oracle
from common.yardstick.sessions import fleet_drivers, horizon_for, oracle_drivers

WARMUP_DAYS = 1
EVAL_SEED_OFFSET = 1000
BASELINES: tuple[str, ...] = ("mpc", "greedy", "uncontrolled", "latest", "random")
DRIVER_BASELINES: tuple[str, ...] = ("mpc", "greedy")  # the baselines that also run with a driver model (§9.7)
WITH_DRIVERS = "+drivers"  # the suffix of a policy planning with a driver model's departures
ORACLE_ERROR_FLOOR_KW2 = 1e-3  # per day: below this the oracle's squared error is solver noise (no ratio)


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
    drivers: dict | None = None  # a sessions replay: the real-driver figures of the reported days (§9.6)
    decision_ms: float | None = None  # median wall time of the policy's decision on the reported days

    @property
    def total_reward(self) -> float:
        return float(self.reward.sum())


def run_policy(config: Config, case: Case, policy: Policy, days: int, name: str | None = None,
               record_soc: bool = True, drivers: StayPredictor | None = None, warmup_days: int = WARMUP_DAYS,
               signals: RecordedSignals | None = None) -> PolicyRun:
    """Run `policy` for `warmup_days` + `days` days in a `FleetSim`, reading per-EV SOC every control step; with
    `drivers` it plans with the departures they predict (docs/design.md §9.7); with `signals` against the curve
    and PV a site really had (a site's gate, §9.8)."""
    case = Case(case)
    sim = FleetSim(config, case, drivers=drivers, signals=signals)
    policy.reset(config, case)
    decision = sim.reset()
    warmup = control_steps(config, warmup_days)
    socs: list[np.ndarray] = []
    took = np.empty(control_steps(config, warmup_days + days))  # each decision's time (`policy.act`), s
    for k in range(took.size):
        if record_soc and k >= warmup:
            socs.append(sim.fleet.soc.copy())
        t0 = time.perf_counter()
        action = policy.act(decision)
        took[k] = time.perf_counter() - t0
        decision, _, _ = sim.step(action)
    kept = sim.days[warmup_days:]
    trace = {c: np.concatenate([t[c] for t in sim.traces[warmup_days:]]) for c in TRACE_COLUMNS}
    p = config.fleet.charge_power_kw
    drivers = None
    if config.fleet.source == "sessions":
        drivers = fleet_drivers(sim.fleet, config, warmup_days, warmup_days + days)
        drivers["forced_per_day"] = float(np.mean([d.forced for d in kept]))
    return PolicyRun(
        name=name or policy.name, case=case,
        reward=np.array([d.reward for d in kept]),
        pv_utilisation=np.array([np.nan if d.pv_utilisation is None else d.pv_utilisation for d in kept])
        if case is Case.pv else None,
        forced=np.array([d.forced for d in kept]), misses=np.array([d.deadline_misses for d in kept]),
        fleet_kw=trace["fleet_kw"], signal_kw=trace["signal_kw"], forced_kw=trace["forced"] * p,
        n_max_kw=trace["n_max"] * p, horizon_reward=float(sum(d.reward for d in sim.days)),
        soc=np.array(socs) if record_soc else None, drivers=drivers,
        decision_ms=1000.0 * float(np.median(took[warmup:])) if took.size > warmup else None,
    )


def _schedule_run(solution: OracleSolution, config: Config) -> PolicyRun:
    """The on/off oracle's own per-EV schedule replayed with the simulator's physics (one more row)."""
    run = oracle_run(solution, config)
    run.name = "oracle_on_off_schedule"
    return run


def on_off_bound_run(solution: OracleSolution, config: Config) -> PolicyRun:
    """The on/off program's optimum on the reported days: its own fleet power and reward (the bound of an
    on/off fleet; over the whole horizon `horizon_reward` is the program's objective)."""
    if solution.model_fleet_kw is None or solution.model_reward_per_day is None:
        raise ValueError("not an on/off oracle solution")
    skip = _warmup_steps(config)
    run = oracle_run(solution, config)
    pv = solution.model_pv_utilisation_per_day
    return dataclasses.replace(
        run, name="oracle_on_off", reward=np.asarray(solution.model_reward_per_day)[WARMUP_DAYS:],
        pv_utilisation=None if pv is None else np.asarray(pv, dtype=float)[WARMUP_DAYS:],
        fleet_kw=solution.model_fleet_kw[skip:], horizon_reward=solution.objective, drivers=None)


def on_off_bound(solution: OracleSolution, config: Config) -> dict:
    """The on/off program's optimum, how well it is proved (MIP gap) and why its replayed schedule loses."""
    return {"objective": solution.objective, "objective_bound": solution.objective_bound,
            "mip_gap": solution.mip_gap, "status": solution.status, "max_fractionality": solution.max_fractionality,
            "horizon_days": solution.days,
            "replay": solution.replay_loss(_warmup_steps(config))}


def _warmup_steps(config: Config) -> int:
    """Simulation steps of the warm-up days (local days: a daylight-saving switch makes one 23 or 25 hours)."""
    return config.time.calendar().day_start_step(WARMUP_DAYS)


def oracle_run(solution: OracleSolution, config: Config) -> PolicyRun:
    """An oracle solution's own figures on the reported days (the continuous one: the bound)."""
    cal = config.time.calendar()
    skip = _warmup_steps(config)
    per_day_miss = np.zeros(solution.days, dtype=np.int64)
    for m in solution.misses:
        per_day_miss[min(cal.day_of_min(m.departure_step * solution.step_min), solution.days - 1)] += 1
    pv = None
    if solution.case is Case.pv and solution.pv_utilisation_per_day is not None:
        pv = np.asarray(solution.pv_utilisation_per_day, dtype=float)[WARMUP_DAYS:]
    return PolicyRun(
        name="oracle", case=solution.case, reward=np.asarray(solution.reward_per_day)[WARMUP_DAYS:], pv_utilisation=pv,
        forced=None, misses=per_day_miss[WARMUP_DAYS:], fleet_kw=solution.fleet_kw[skip:],
        signal_kw=solution.signal_kw[skip:], forced_kw=None, n_max_kw=None, horizon_reward=solution.reward,
        simulated=False,
        drivers=oracle_drivers(solution, config, WARMUP_DAYS) if config.fleet.source == "sessions" else None,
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
    share_of_oracle: float | None  # PV: used / the continuous oracle's used (tracking: None, see the module doc)
    on_off_multiple: float | None  # tracking: squared error / the on/off bound's (PV: None)
    vs_greedy_mean: float | None  # paired per-day difference to greedy (reward, or PV utilisation)
    vs_greedy_std: float | None
    decision_ms: float | None  # median wall time of a decision on the reported days (None: an oracle's schedule)
    horizon_reward: float

    def as_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in self.__dict__.items()}


def _pv_used(run: PolicyRun) -> float:
    return float(np.minimum(run.signal_kw, run.fleet_kw).sum())


def measure(run: PolicyRun) -> np.ndarray:
    """The per-day figure a case is judged by: PV utilisation (pv) or the reward (tracking)."""
    return run.pv_utilisation if run.case is Case.pv else run.reward  # type: ignore[return-value]


def share_of_oracle(run: PolicyRun, oracle: PolicyRun) -> float | None:
    """PV: Σ min(PV, P) / the continuous oracle's; tracking: None (the oracle's error is ≈ 0)."""
    if run.case is not Case.pv:
        return None
    o = _pv_used(oracle)
    return _pv_used(run) / o if o > 0 else None


def on_off_multiple(run: PolicyRun, bound: PolicyRun | None) -> float | None:
    """Tracking: Σ (P_ref − P)² / the on/off bound's on the same days; PV: None."""
    if run.case is Case.pv or bound is None:
        return None
    o = -bound.total_reward
    return (-run.total_reward) / o if o > ORACLE_ERROR_FLOOR_KW2 * bound.reward.size else None


def summarise(run: PolicyRun, oracle: PolicyRun | None, bound: PolicyRun | None = None,
              greedy: PolicyRun | None = None, decision_ms: float | None = None) -> PolicyRow:
    pv = run.pv_utilisation
    diff = measure(run) - measure(greedy) if greedy is not None else None
    return PolicyRow(
        name=run.name, reward_mean=float(run.reward.mean()), reward_std=float(run.reward.std()),
        pv_utilisation_mean=float(np.nanmean(pv)) if pv is not None else None,
        pv_utilisation_std=float(np.nanstd(pv)) if pv is not None else None,
        forced_per_day=float(run.forced.mean()) if run.forced is not None else None,
        deadline_misses=int(run.misses.sum()),
        share_of_oracle=share_of_oracle(run, oracle) if oracle is not None else None,
        on_off_multiple=on_off_multiple(run, bound),
        vs_greedy_mean=float(np.nanmean(diff)) if diff is not None else None,
        vs_greedy_std=float(np.nanstd(diff)) if diff is not None else None,
        decision_ms=decision_ms, horizon_reward=run.horizon_reward,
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
    on_off_bound: dict | None = None  # the on/off program's optimum, MIP gap and replay loss (`on_off_bound()`)
    above_on_off_bound: list[str] = field(default_factory=list)  # simulated policies above it over the horizon
    notes: list[str] = field(default_factory=list)
    driver_calibration: dict | None = None  # the driver model on the reported days' stays (§9.7)

    def row(self, name: str) -> PolicyRow:
        return next(r for r in self.rows if r.name == name)

    def as_dict(self) -> dict:
        return {
            "case": self.case.value, "days": self.days, "warmup_days": WARMUP_DAYS, "seed": self.seed,
            "n_evs": self.n_evs, "config_digest": self.config_digest,
            "share_of_oracle": "pv: PV used / the continuous oracle's PV used",
            "on_off_multiple": "tracking: squared error / the on/off bound's on the reported days (lower is better)",
            "vs_greedy": "per-day difference to greedy on the same days (reward, or PV utilisation), mean and std",
            "policies": [r.as_dict() for r in self.rows],
            "per_day_reward": {n: [float(x) for x in r.reward] for n, r in self.runs.items()},
            "oracle_on_off_gap": self.oracle_on_off_gap, "oracle_seconds": self.oracle_seconds,
            "bound_violations": self.bound_violations,
            "beats_oracle_on_reported_days": self.beats_oracle_on_reported_days,
            **({"on_off_bound": self.on_off_bound, "above_on_off_bound": self.above_on_off_bound}
               if self.on_off_bound is not None else {}),
            "notes": self.notes,
            **({"drivers": self.drivers()} if self.drivers() else {}),
            **({"driver_model": self.driver_calibration} if self.driver_calibration is not None else {}),
        }

    def drivers(self) -> dict[str, dict]:
        """A sessions replay: the real-driver figures per policy (the oracle's knows the real departures)."""
        return {n: r.drivers for n, r in self.runs.items() if r.drivers is not None}


def evaluate_policies(config: Config, case: Case, days: int, policies: dict[str, Policy] | None = None,
                      baselines: tuple[str, ...] = BASELINES, on_off: bool = True,
                      record_soc: bool = True,
                      on_progress: Callable[[str, int, int], None] | None = None,
                      drivers: StayPredictor | None = None, driver_policies: dict[str, Policy] | None = None,
                      driver_baselines: tuple[str, ...] = DRIVER_BASELINES) -> CaseEvaluation:
    """Both oracles, `policies` (name → policy: fqi, dqn, …) and the baselines on the same days.

    With a driver model (`drivers`, docs/design.md §9.7) the `driver_policies` (name → policy, e.g.
    `fqi+drivers`) and each of `driver_baselines` among the baselines (as `NAME+drivers`) run with it too, on
    the same days, beside the policies that plan with the declared departures.

    `on_progress(label, done, total)` (a progress bar) is called before each oracle solve and
    policy run, `label` naming it, and once more when all `total` are done (label "done").
    """
    if days < 1:
        raise ValueError("days must be at least 1")
    case = Case(case)
    policies = policies or {}
    driver_policies = driver_policies or {} if drivers is not None else {}
    paired = [b for b in baselines if b in driver_baselines] if drivers is not None else []
    total = 1 + (1 if on_off else 0) + len(policies) + len(baselines) + len(driver_policies) + len(paired)
    done = 0

    def starting(label: str) -> None:
        nonlocal done
        if on_progress is not None:
            on_progress(label, done, total)
        done += 1

    horizon_days = WARMUP_DAYS + days
    h = horizon_for(config, case, horizon_days)
    record_soc = record_soc and config.fleet.source != "sessions"  # a replay has no battery to read
    starting("continuous oracle")
    cont = solve_oracle(config, case, horizon_days, horizon=h)
    runs: dict[str, PolicyRun] = {"oracle": oracle_run(cont, config)}
    gap = sol = None
    seconds = cont.solve_seconds + cont.build_seconds
    if on_off:
        starting("on/off oracle")
        sol = solve_oracle(config, case, horizon_days, on_off=True, horizon=h)
        seconds += sol.solve_seconds + sol.build_seconds
        gap = float(cont.objective - sol.objective)
        runs["oracle_on_off"] = on_off_bound_run(sol, config)
        runs["oracle_on_off_schedule"] = _schedule_run(sol, config)
    contenders: list[tuple[str, Policy, StayPredictor | None]] = [
        *((n, p, drivers) for n, p in driver_policies.items()), *((n, p, None) for n, p in policies.items())]
    for b in baselines:
        if b in paired:
            contenders.append((f"{b}{WITH_DRIVERS}", make_policy(b), drivers))
        contenders.append((b, make_policy(b), None))
    for name, pol, drv in contenders:
        starting(name)
        runs[name] = run_policy(config, case, pol, days, name, record_soc, drv)
    if on_progress is not None:
        on_progress("done", done, total)
    oracle = runs["oracle"]
    on_off_run, greedy = runs.get("oracle_on_off"), runs.get("greedy")
    rows = [summarise(r, oracle, on_off_run, greedy, r.decision_ms) for r in runs.values()]
    tol = 1e-6 * max(1.0, abs(cont.objective))
    bound = cont.objective
    # The on/off program's own figures are not a fleet's: its EVs draw P through the step that fills them, so where
    # part-steps matter (a replay's stations) it can track better than any physics; its replay is checked.
    violations = [n for n, r in runs.items() if n not in ("oracle", "oracle_on_off") and r.horizon_reward > bound + tol]
    beats = [n for n, r in runs.items() if n != "oracle" and r.total_reward > oracle.total_reward + tol]
    ev = CaseEvaluation(case, days, config.seed, config.fleet.n_evs, config.digest(), runs, rows, gap, seconds,
                        violations, beats)
    if sol is not None:
        ev.on_off_bound = on_off_bound(sol, config)
        best = sol.objective_bound if sol.objective_bound is not None else sol.objective
        ev.above_on_off_bound = [n for n, r in runs.items() if n not in ("oracle", "oracle_on_off")
                                 and r.horizon_reward > best + 1e-6 * max(1.0, abs(best))]
    return ev
