"""Simulated days per second of the in-process simulator under the greedy policy.

    python benchmarks/bench_sim.py [--days N] [--case load|ramp|pv]

Prints, for 100 and 10,000 EVs, the wall time per simulated day (best of 3 runs after a warm-up
day, to damp the noise of a shared machine) and days per second, against the targets of issue 2
(100 EVs: < 50 ms per day; 10,000 EVs: < 2 s per day).
"""

from __future__ import annotations

import argparse
import time

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.sim.simulator import simulate

TARGET_S = {100: 0.050, 10_000: 2.0}


def seconds_per_day(n_evs: int, days: int, case: Case, repeats: int = 3) -> float:
    config = Config(seed=1).with_fleet_size(n_evs)
    simulate(config, make_policy("greedy"), 1, case)  # warm caches (PV curves, imports)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        simulate(config, make_policy("greedy"), days, case)
        best = min(best, time.perf_counter() - t0)
    return best / days


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--days", type=int, default=5)
    ap.add_argument("--case", choices=[c.value for c in Case], default=None, help="default: all three")
    args = ap.parse_args()
    cases = [Case(args.case)] if args.case else list(Case)
    print(f"{'case':<5} {'EVs':>7} {'s/day':>9} {'days/s':>9} {'target s/day':>13}  ok")
    for case in cases:
        for n in TARGET_S:
            s = seconds_per_day(n, args.days if n <= 1000 else max(1, args.days // 2), case)
            ok = "yes" if s < TARGET_S[n] else "NO"
            print(f"{case.value:<5} {n:>7} {s:>9.4f} {1 / s:>9.1f} {TARGET_S[n]:>13.3f}  {ok}")


if __name__ == "__main__":
    main()
