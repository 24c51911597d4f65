"""Training speed and quality: the default FQI against the paper's plain algorithm (--exact-paper).

    python benchmarks/bench_train.py [--case load] [--days 75] [--seeds 1 2 3] [--eval-days 5]
                                     [--regressors extra_trees random_forest] [--no-exact] [--json FILE]

For every seed and regressor it trains the full protocol both ways on the same simulated days,
then evaluates each final Q-function greedily on the same held-out days (seed + 1000, so other
EVs and other days than training; day 0 of the evaluation is dropped). It prints the wall time
of each run, the speed-up ratio exact / fast measured in this one process, and held-out reward
(mean ± std over seeds), beside myopic greedy on the same held-out days.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from common.learn.fqi import FittedQIteration
from common.learn.training import evaluate, train
from common.model.config import Case, Config

HELD_OUT_OFFSET = 1000


def run(case: Case, days: int, seed: int, regressor: str, exact: bool, eval_days: int) -> dict:
    cfg = Config(seed=seed)
    learner = FittedQIteration(regressor=regressor, exact=exact, random_state=seed)
    t0 = time.perf_counter()
    result = train(cfg, case, days, learner)
    seconds = time.perf_counter() - t0
    held = evaluate(cfg.with_overrides(seed=seed + HELD_OUT_OFFSET), case, result.model, eval_days)
    return {
        "case": case.value, "seed": seed, "regressor": regressor, "mode": "exact-paper" if exact else "fast",
        "train_seconds": seconds, "fit_seconds": sum(e.fit_seconds for e in result.log),
        "held_out_reward": statistics.fmean(d.reward for d in held),
        "held_out_misses": sum(d.deadline_misses for d in held),
    }


def _ms(xs: list[float]) -> str:
    return f"{statistics.fmean(xs):,.1f} ± {statistics.stdev(xs):,.1f}" if len(xs) > 1 else f"{xs[0]:,.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=[c.value for c in Case], default="load")
    ap.add_argument("--days", type=int, default=75)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--eval-days", type=int, default=5)
    ap.add_argument("--regressors", nargs="+", default=["extra_trees"], choices=["extra_trees", "random_forest"])
    ap.add_argument("--no-exact", action="store_true", help="time the fast learner only")
    ap.add_argument("--json", default=None, help="also write every run's figures to this file")
    args = ap.parse_args()
    case = Case(args.case)
    rows: list[dict] = []
    modes = [False] if args.no_exact else [False, True]
    print(f"{'regressor':<14} {'mode':<12} {'seed':>4} {'train s':>9} {'held-out reward/day':>20} {'misses':>6}")
    for seed in args.seeds:
        for regressor in args.regressors:
            for exact in modes:
                r = run(case, args.days, seed, regressor, exact, args.eval_days)
                rows.append(r)
                print(f"{r['regressor']:<14} {r['mode']:<12} {seed:>4} {r['train_seconds']:>9.1f} "
                      f"{r['held_out_reward']:>20,.1f} {r['held_out_misses']:>6}", flush=True)
                if args.json:
                    with open(args.json, "w") as f:
                        json.dump(rows, f, indent=2)
    greedy = [statistics.fmean(d.reward for d in evaluate(Config(seed=s + HELD_OUT_OFFSET), case, None,
                                                          args.eval_days, "greedy")) for s in args.seeds]
    print(f"\n{case.value} case, {args.days} days, seeds {args.seeds}, held-out {args.eval_days} days")
    print(f"{'regressor':<14} {'mode':<12} {'train s (mean ± std)':>22} {'held-out reward/day':>26}")
    for regressor in args.regressors:
        for mode in ("fast", "exact-paper")[: len(modes)]:
            sel = [r for r in rows if r["regressor"] == regressor and r["mode"] == mode]
            print(f"{regressor:<14} {mode:<12} {_ms([r['train_seconds'] for r in sel]):>22} "
                  f"{_ms([r['held_out_reward'] for r in sel]):>26}")
        if len(modes) == 2:
            ratios = [e["train_seconds"] / f["train_seconds"] for f, e in zip(
                [r for r in rows if r["regressor"] == regressor and r["mode"] == "fast"],
                [r for r in rows if r["regressor"] == regressor and r["mode"] == "exact-paper"], strict=True)]
            print(f"{regressor:<14} speed-up exact/fast: {_ms(ratios)}×")
    print(f"{'greedy':<14} {'(baseline)':<12} {'':>22} {_ms(greedy):>26}")


if __name__ == "__main__":
    main()
