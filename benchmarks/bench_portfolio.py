"""A portfolio's tracking error: one purchased curve split across sites from their flexibility, against the same
sites each following a fixed share of it (issue 16 part 3; docs/design.md §8.2).

    python benchmarks/bench_portfolio.py [--evs 30,60,100,20] [--days 2] [--seed 1] [--policy greedy]

Case 0 (load) sites of the sizes given, seeds seed, seed+1, …; the portfolio buys the sum of the sites' own
purchased curves (§5.2), so a site's fixed share (its part of the expected energy) is exactly its own curve.
Rows, all in process and in lockstep (the bus's trajectory, docs/services.md):

- fixed shares: every site follows its share alone;
- portfolio, one step late: what `evfleet portfolio` does on the bus — each control step's split is made from
  the sites' telemetry of the step before (band `n_min … n_max` in kW and energy still needed), and each site
  follows its split for the next control step (its share of the curve beyond it);
- portfolio, in the lockstep: the split from the sites' bands of the very step (the bound of the method).

One warm-up day, then `--days` reported: RMSE and squared error of the portfolio's power against its curve,
per simulation step; the sites' deadline misses.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from common.control.dispatch import band_kw
from common.control.policy import Decision
from common.control.portfolio import fixed_shares, split_kw
from common.control.registry import make_policy
from common.model.config import Case, Config
from common.sim.simulator import FleetSim, control_steps, simulated_reference


def _bands(decisions: list[Decision]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    bands = np.array([band_kw(d.sets, d.view) for d in decisions])
    need = np.array([float(d.select(("need_kwh",))[0]) for d in decisions])
    return bands[:, 0], bands[:, 1], need


def run(configs: list[Config], policy: str, days: int, mode: str) -> tuple[np.ndarray, np.ndarray, int]:
    """(portfolio kW per step, the portfolio's curve per step, deadline misses) over `days` whole days."""
    sims = [FleetSim(c, Case.load) for c in configs]
    pols = [make_policy(policy) for _ in sims]
    for p, c in zip(pols, configs, strict=True):
        p.reset(c, Case.load)
    decisions = [s.reset() for s in sims]
    t = configs[0].time
    step_s, spc, epoch = t.control_step_min * 60.0, t.steps_per_control, t.calendar().epoch_s
    # Every site's own curve over the run: what its fixed share follows; the portfolio buys their sum.
    own = np.array([simulated_reference(c, Case.load, 0, days + 1)[2] for c in configs])
    curve = own.sum(axis=0)
    shares = fixed_shares(own.sum(axis=1))

    def split(c: int, basis: list[Decision]) -> None:  # control step c's portfolio kW over the sites
        share = split_kw(float(curve[c * spc:(c + 1) * spc].mean()), *_bands(basis), shares)
        for s, kw in zip(sims, share, strict=True):
            s.curve.put(epoch + c * step_s, step_s, [kw])

    for c in range(control_steps(configs[0], days)):
        basis = decisions  # step c's: what the sites' telemetry of step c says
        if mode == "lockstep":  # the split of step c from step c's own bands, then decided again on it
            split(c, basis)
            decisions = [s.redecide() for s in sims]
        elif mode == "late":  # step c+1's split from step c's telemetry, there before step c+1 is decided
            split(c + 1, basis)
        out = [s.step(p.act(d)) for s, p, d in zip(sims, pols, decisions, strict=True)]
        decisions = [o[0] for o in out]
        if mode == "late" and any("day_summary" in o[2] for o in out):  # a new day's curve went in over it
            split(c + 1, basis)
            decisions = [s.redecide() for s in sims]
    fleet = sum(s.records.trace_columns()["fleet_kw"] for s in sims)
    misses = sum(sum(d.deadline_misses for d in s.days) for s in sims)
    return fleet, curve[: fleet.size], misses


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--evs", default="30,60,100,20", help="EVs of each site, comma-separated")
    ap.add_argument("--days", type=int, default=2, help="days reported, after one warm-up day")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--policy", default="greedy")
    args = ap.parse_args()
    sizes = [int(x) for x in args.evs.split(",")]
    configs = [Config(seed=args.seed + i).with_fleet_size(n) for i, n in enumerate(sizes)]
    spd = configs[0].time.steps_per_day
    print(f"{len(sizes)} load sites of {args.evs} EVs, seeds {args.seed}…, {args.policy}, "
          f"days 1–{args.days} after a warm-up day")
    print(f"{'mode':<28} {'RMSE kW':>8} {'kW² a day':>12} {'misses':>7} {'s':>6}")
    for mode, label in [("fixed", "fixed shares"), ("late", "portfolio, one step late"),
                        ("lockstep", "portfolio, in the lockstep")]:
        t0 = time.perf_counter()
        fleet, ref, misses = run(configs, args.policy, args.days + 1, mode)
        err = (fleet - ref)[spd:]
        print(f"{label:<28} {np.sqrt(np.mean(err ** 2)):>8.2f} {np.sum(err ** 2) / args.days:>12,.0f} {misses:>7} "
              f"{time.perf_counter() - t0:>6.1f}")


if __name__ == "__main__":
    main()
