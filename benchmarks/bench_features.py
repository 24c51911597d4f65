"""Does FQI lose to greedy for want of what greedy sees? Train with one more state feature.

    python benchmarks/bench_features.py [--case load] [--seeds 1 2 3] [--days 75] [--eval-days 5]

The paper's state (docs/design.md §4) has no direct view of the signal the reward compares the fleet
with: the reference is only implied by the minute of day, and the PV by the past hour's energy.
Myopic greedy acts on the reference ahead and on the latest PV sample. This experiment appends
that one number (`signal_kw`: the reference of the coming step, or the latest PV sample) to the
state, trains the default learner on the same seeds with and without it, and prints held-out
reward (seed + 1000, day 0 dropped) beside greedy. It changes nothing outside this process.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics

import numpy as np

import common.sim.simulator as simulator
from common.control.controller import Controller
from common.control.policy import Decision
from common.learn.fqi import FittedQIteration
from common.learn.training import evaluate, train
from common.model.config import Case, Config


class SignalController(Controller):
    """The aggregator's controller with the signal it is judged against appended to the state."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        self.features = (*self.features, "signal_kw")

    def decide(self, now_min: int) -> Decision:
        d = super().decide(now_min)
        return dataclasses.replace(d, state=np.append(d.state, d.signal_kw[0]), features=self.features)


_PAPER_FEATURES = simulator.feature_names


def with_signal_feature(enabled: bool) -> None:
    """Switch the in-process simulator (and so training and evaluation) to the extended state."""
    simulator.feature_names = (lambda case: (*_PAPER_FEATURES(case), "signal_kw")) if enabled else _PAPER_FEATURES
    simulator.Controller = SignalController if enabled else Controller


def held_out(case: Case, seed: int, days: int, eval_days: int) -> float:
    cfg = Config(seed=seed)
    result = train(cfg, case, days, FittedQIteration(random_state=seed))
    return statistics.fmean(d.reward for d in evaluate(cfg.with_overrides(seed=seed + 1000), case,
                                                       result.model, eval_days))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=[c.value for c in Case], default="load")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--days", type=int, default=None, help="default 75 (load, ramp) or 60 (pv)")
    ap.add_argument("--eval-days", type=int, default=5)
    args = ap.parse_args()
    case = Case(args.case)
    days = args.days or (60 if case is Case.pv else 75)
    rows = {}
    for label, enabled in (("paper state", False), ("+ signal_kw", True)):
        with_signal_feature(enabled)
        rows[label] = [held_out(case, s, days, args.eval_days) for s in args.seeds]
        print(f"{label:<12} " + "  ".join(f"{x:,.1f}" for x in rows[label]), flush=True)
    with_signal_feature(False)
    rows["greedy"] = [statistics.fmean(d.reward for d in evaluate(Config(seed=s + 1000), case, None, args.eval_days,
                                                                   "greedy")) for s in args.seeds]
    print(f"\n{case.value} case, {days} days, seeds {args.seeds}: held-out reward per day, mean ± std")
    for label, xs in rows.items():
        sd = statistics.stdev(xs) if len(xs) > 1 else 0.0
        print(f"{label:<12} {statistics.fmean(xs):>14,.1f} ± {sd:,.1f}")


if __name__ == "__main__":
    main()
