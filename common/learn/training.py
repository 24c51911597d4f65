"""The training protocol of docs/design.md §6: act for a day, record, refit on everything, repeat.

Day 0 has no Q yet (the paper's learner acts randomly in H_t; evfleet's explores around greedy);
day d acts ε_d-greedily on the Q fitted after day d−1. The simulator runs on across days, so the
fleet a day starts with is the one the previous day left.
"""

from __future__ import annotations

import csv
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from common.control.beliefs import StayPredictor
from common.control.policy import Decision
from common.learn.experience import Experience, Observed
from common.learn.fqi import FitReport, FittedQIteration, FQIPolicy
from common.learn.qfunction import QFunction
from common.learn.qmodel import QModel
from common.model.config import Case, Config
from common.sim.records import DaySummary
from common.sim.simulator import FleetSim, simulate


@dataclass
class DayLog:
    day: int
    epsilon: float
    reward: float
    pv_utilisation: float | None
    forced: int
    deadline_misses: int
    convergence: float | None  # C_d^K
    fit_seconds: float
    n_transitions: int

    @staticmethod
    def columns() -> list[str]:
        return ["day", "epsilon", "reward", "pv_utilisation", "forced", "deadline_misses", "convergence",
                "fit_seconds", "n_transitions"]


@dataclass
class TrainResult:
    model: QModel
    log: list[DayLog]
    snapshots: dict[int, QModel] = field(default_factory=dict)  # Q after day d, for d asked
    fit_reports: list[FitReport] = field(default_factory=list)
    experience: Experience | None = None


class OnlineTrainer:
    """The pieces of Algorithm 1 that any loop producing transitions shares: `train()` in process and
    the aggregator's `--learn` over the bus.

    The acting policy is an `FQIPolicy` on the `policy` stream 1 with the learner's exploration: day 0
    has no Q yet (uniform exploration: random; around the incumbent: greedy ± an offset), day d is
    ε_d-greedy on the Q of the last finished refit. `observe` keeps what the learner needs of a
    decision (call it when the decision is made: the view behind it moves on); `record` adds a
    transition; `fit` refits the learner on experience (all so far by default) and returns the report
    and a frozen `QModel`; `install` swaps the acting Q in one reference assignment under a lock, so a
    refit running in another thread never exposes a half-built Q to `act`.
    """

    def __init__(self, config: Config, case: Case, learner: FittedQIteration) -> None:
        self.config, self.case, self.learner = config, Case(case), learner
        self.features = learner.feature_names(self.case)
        self.policy = FQIPolicy(None, epsilon=learner.epsilon(0), explore=learner.explore,
                                explore_width=learner.explore_width)
        self.policy.reset(config, self.case)
        self.experience = Experience(len(self.features), features=self.features)
        self._lock = threading.Lock()

    def begin_day(self, day: int) -> None:
        self.policy.epsilon = self.learner.epsilon(day)

    def act(self, decision: Decision) -> int:
        with self._lock:
            return self.policy.act(decision)

    def observe(self, decision: Decision) -> Observed:
        return Observed.of(decision, self.features)

    def record(self, s: Observed, action: int, reward: float, s2: Observed) -> None:
        self.experience.add_observed(s, action, reward, s2)

    def fit(self, trained_days: int, experience: Experience | None = None) -> tuple[FitReport, QModel]:
        """Refit on `experience` (default: all recorded); the acting Q is not touched (see `install`)."""
        report = self.learner.fit(self.experience if experience is None else experience).fit_report_
        model = QModel.from_learner(self.learner, self.config, self.case, self.features, trained_days=trained_days)
        return report, model

    def install(self, q: QFunction) -> None:
        with self._lock:
            self.policy.q = q


def train(config: Config, case: Case, days: int, learner: FittedQIteration,
          snapshot_days: tuple[int, ...] = (), on_day: Callable[[DayLog], None] | None = None,
          drivers: StayPredictor | None = None, epochs: int = 1) -> TrainResult:
    """Train for `days` days; the returned model is Q after the last day's fit. With `drivers` the controller
    plans with the departures they predict, and the learner must read their inputs (`driver_features`).
    `epochs` > 1 replays the same days again from the start (a recorded site's drivers do not depend on the
    controller, so its history can be lived more than once); the log and exploration count the days lived."""
    if days < 1 or epochs < 1:
        raise ValueError("days and epochs must be at least 1")
    if (drivers is not None) != bool(learner.driver_features):
        raise ValueError("a learner reads the driver model's inputs (driver_features) exactly when it trains with one")
    sim = FleetSim(config, case, drivers=drivers)
    trainer = OnlineTrainer(config, sim.case, learner)
    exp = trainer.experience
    decision = sim.reset()
    log: list[DayLog] = []
    snapshots: dict[int, QModel] = {}
    reports: list[FitReport] = []
    model: QModel | None = None
    for day in range(days * epochs):
        if day and day % days == 0:  # the next pass over the same days, from an empty site again
            decision = sim.reset()
        trainer.begin_day(day)
        summary: DaySummary | None = None
        s = trainer.observe(decision)
        while summary is None:
            action = trainer.act(decision)
            decision, reward, info = sim.step(action)
            s2 = trainer.observe(decision)
            trainer.record(s, action, reward, s2)
            s = s2
            summary = info.get("day_summary")
        report, model = trainer.fit(trained_days=day + 1)
        reports.append(report)
        trainer.install(model.q_function())
        if day in snapshot_days:
            snapshots[day] = model
        entry = DayLog(day, learner.epsilon(day), summary.reward, summary.pv_utilisation, summary.forced,
                       summary.deadline_misses, report.convergence[-1] if report.convergence else None,
                       report.seconds, exp.n)
        log.append(entry)
        if on_day is not None:
            on_day(entry)
    assert model is not None
    return TrainResult(model, log, snapshots, reports, exp)


def evaluate(config: Config, case: Case, model: QModel | None, days: int, policy_name: str = "fqi") -> list[DaySummary]:
    """Held-out days under a greedy Q (or a baseline by name when `model` is None); day 0 dropped."""
    from common.control.registry import make_policy

    policy = FQIPolicy(model.q_function(), epsilon=0.0) if model is not None else make_policy(policy_name)
    return simulate(config, policy, days + 1, case).days[1:]


def write_training_outputs(result: TrainResult, out: Path) -> list[Path]:
    """model.npz, snapshots/day_DDD.npz, training_log.csv, convergence.csv (C_d^k of every iteration)
    and training.png (the paper's Fig. 4)."""
    out = Path(out)
    paths = [out / "model.npz", out / "training_log.csv", out / "training.png"]
    result.model.save(paths[0])
    for day, snap in sorted(result.snapshots.items()):
        p = out / "snapshots" / f"day_{day:03d}.npz"
        snap.save(p)
        paths.append(p)
    with paths[1].open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(DayLog.columns())
        for e in result.log:
            w.writerow(["" if (v := getattr(e, c)) is None else v for c in DayLog.columns()])
    conv = out / "convergence.csv"
    with conv.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["day", "iteration", "mean_best_q", "convergence"])
        for day, rep in enumerate(result.fit_reports):
            # C^k compares Q̄^k with Q̄^(k−1); the first Q̄ of a day has nothing before it that day.
            lag = len(rep.mean_best_q) - len(rep.convergence)
            for k, q in enumerate(rep.mean_best_q):
                c = rep.convergence[k - lag] if k >= lag else ""
                w.writerow([day, k, q, c])
    paths.append(conv)
    plot_training(result.log, paths[2], result.model.case)
    return paths


def plot_training(log: list[DayLog], path: Path, case: Case) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    days = [e.day for e in log]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, dpi=110)
    ax1.plot(days, [e.reward for e in log], marker="o", ms=3)
    ax1.set_ylabel("reward per day" + (" (kW²)" if case is not Case.pv else " (kW·steps)"))
    ax1.set_title(f"FQI training, {case.value} case")
    ax1.grid(alpha=0.3)
    conv = [(e.day, e.convergence) for e in log if e.convergence is not None and e.convergence > 0]
    if conv:
        ax2.semilogy(*zip(*conv, strict=True), marker="o", ms=3, color="tab:red")
    ax2.set_ylabel("convergence $C_d^K$")
    ax2.set_xlabel("day")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
