"""What modulation buys on a mixed fleet (docs/design.md §9.3): greedy's and the oracle's tracking error when the
same stations (3.7, 7.4, 11 and 22 kW) are on/off, and when they modulate (IEC 61851 minimum 6 A: 1.4 kW on one
phase, 4.1 kW on three).

    python benchmarks/bench_modulation.py [--case load] [--evs 20] [--days 2] [--seed 1] [--time-limit 120]

One warm-up day, then `--days` reported (the evaluation's protocol, docs/design.md §7.4). Rows: greedy (the
simulator, least-laxity dispatch with the marginal EV modulated), the oracle's on/off program (on/off stations
as on/off: a MILP stopped at `--time-limit`, its MIP gap said; modulating stations continuous: an LP) and the
continuous bound (every EV in [0, max]). The paper's homogeneous 5 kW on/off fleet of the same size is the
first block, for scale.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.sim.simulator import simulate
from common.yardstick.oracle import build_horizon, solve_oracle

KINDS = [(0.30, 3.7, 1.4), (0.30, 7.4, 1.4), (0.25, 11.0, 4.1), (0.15, 22.0, 4.1)]  # share, max kW, min kW


def config(case: Case, evs: int, seed: int, stations: str) -> Config:
    fleet: dict = {"n_evs": evs}
    if stations != "paper":
        modulating = stations == "modulating"
        fleet["chargers"] = [{"share": s, "max_power_kw": hi, "min_power_kw": lo, "modulating": modulating}
                             for s, hi, lo in KINDS]
    return Config.model_validate({"seed": seed, "case": case.value, "fleet": fleet})


def figures(reward_per_day: np.ndarray, fleet_kw: np.ndarray, signal_kw: np.ndarray, spd: int) -> str:
    err = (signal_kw - fleet_kw)[spd:]
    return f"{np.mean(reward_per_day[1:]):>12,.0f} kW²/day   RMSE {np.sqrt(np.mean(err ** 2)):6.2f} kW"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", choices=["load", "ramp"], default="load")
    ap.add_argument("--evs", type=int, default=20)
    ap.add_argument("--days", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--time-limit", type=float, default=120.0)
    a = ap.parse_args()
    case, days = Case(a.case), a.days + 1
    print(f"{a.case}, {a.evs} EVs, seed {a.seed}, days 1–{a.days} after a warm-up day")
    for stations in ("paper", "on/off", "modulating"):
        cfg = config(case, a.evs, a.seed, stations)
        spd = cfg.time.steps_per_day
        g = simulate(cfg, make_policy("greedy"), days, case)
        line = figures(np.array([d.reward for d in g.days]), g.trace["fleet_kw"], g.trace["signal_kw"], spd)
        print(f"{stations:>10}  greedy          {line}")
        h = build_horizon(cfg, case, days)
        t0 = time.perf_counter()
        o = solve_oracle(cfg, case, days, on_off=True, horizon=h, time_limit=a.time_limit)
        bound = "" if o.objective_bound is None or o.status == "optimal" else (
            f" (model objective {o.objective / days:,.0f}, its bound {o.objective_bound / days:,.0f} kW²/day, "
            f"all {days} days)")
        print(f"{'':>10}  oracle (on/off) {figures(o.reward_per_day, o.fleet_kw, o.signal_kw, spd)}   "
              f"{o.status}{bound}, {time.perf_counter() - t0:.0f} s")
        c = solve_oracle(cfg, case, days, horizon=h)
        print(f"{'':>10}  continuous      {figures(c.reward_per_day, c.fleet_kw, c.signal_kw, spd)}")


if __name__ == "__main__":
    main()
