"""Solve times and objectives of the oracle (common/yardstick/oracle.py) for 1 and 7 days, 100 EVs.

    python benchmarks/bench_oracle.py [--evs N] [--seed S] [--hold] [--replay]

For each case prints the horizon build time, the continuous program's solve time and objective
(the bound on every policy), the on/off program's solve time, its model objective and its reward
executed with the simulator's physics, and the ratio on/off reward / continuous objective.
Target (issue 4): 7 days × 100 EVs solve in under 5 s per case. `--hold` adds the MILP variant
with the fleet count held over each control step (1 day only, 60 s limit); `--replay` adds the
on/off solution replayed through the simulator by `OraclePolicy`.
"""

from __future__ import annotations

import argparse
import time

from common.model.config import Case, Config
from common.sim.simulator import simulate
from common.yardstick.oracle import OraclePolicy, build_horizon, solve_oracle

TARGET_S = 5.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--evs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--hold", action="store_true")
    ap.add_argument("--replay", action="store_true")
    args = ap.parse_args()
    config = Config(seed=args.seed).with_fleet_size(args.evs)
    build_horizon(config, Case.pv, 1)  # warm the PV caches and imports
    print(f"{args.evs} EVs, seed {args.seed}; rewards in the simulator's units (pv: kW·steps, tracking: −kW²)")
    header = (f"{'case':5} {'days':>4} {'build s':>8} {'cont s':>7} {'cont objective':>15} {'on/off s':>8} "
              f"{'on/off model':>13} {'on/off reward':>14} {'ratio':>6} {'misses':>6}")
    print(header)
    slow = []
    for case in (Case.pv, Case.load, Case.ramp):
        for days in (1, 7):
            t0 = time.perf_counter()
            h = build_horizon(config, case, days)
            build_s = time.perf_counter() - t0
            cont = solve_oracle(config, case, days, horizon=h)
            on_off = solve_oracle(config, case, days, on_off=True, horizon=h)
            ratio = on_off.reward / cont.objective if cont.objective else float("nan")
            print(f"{case.value:5} {days:4d} {build_s:8.2f} {cont.solve_seconds:7.2f} {cont.objective:15.1f} "
                  f"{on_off.solve_seconds:8.2f} {on_off.objective:13.1f} {on_off.reward:14.1f} {ratio:6.3f} "
                  f"{len(cont.misses):6d}")
            if case is Case.pv:
                print(f"      PV utilisation: continuous {cont.pv_utilisation:.4f}, on/off {on_off.pv_utilisation:.4f}")
            if days == 7 and cont.solve_seconds > TARGET_S:
                slow.append(case.value)
            if args.replay:
                r = simulate(config, OraclePolicy(on_off), days, case)
                print(f"      replayed on/off count: reward {sum(d.reward for d in r.days):.1f} "
                      f"(per day {[round(d.reward, 1) for d in r.days]})")
            if args.hold and days == 1:
                held = solve_oracle(config, case, days, on_off=True, hold_control_step=True, horizon=h,
                                    time_limit=60)
                print(f"      hold: {held.status}, {held.solve_seconds:.1f} s, model {held.objective:.1f}, "
                      f"reward {held.reward:.1f}")
    print(f"target: 7 days under {TARGET_S:g} s per case: " + ("met" if not slow else f"missed for {', '.join(slow)}"))


if __name__ == "__main__":
    main()
