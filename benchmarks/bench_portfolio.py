"""A portfolio's tracking error: one purchased curve split across sites from their flexibility, against the same
sites each following a fixed share of it (issue 16 part 3; docs/design.md §8.2).

    python benchmarks/bench_portfolio.py [--evs 30,60,100,20] [--days 2] [--seed 1 | --seeds 1,5,9]
                                         [--curve load|ramp] [--policy greedy]

Case 0 (load) sites of the sizes given; a seed set `s` gives the sites seeds s, s+1, …. With `--curve load`
(the default) the portfolio buys the sum of the sites' own purchased curves (§5.2), so a site's fixed share (its
part of the expected energy) is exactly its own curve; with `--curve ramp` it buys the sum of their case-1 (ramp)
curves instead — the same energy, another shape, so that no site's share is its own curve. Rows, all in process and
in lockstep (the bus's trajectory, docs/services.md):

- fixed shares: every site follows its share alone;
- portfolio, one step late: what `evfleet portfolio` does on the bus — each control step's split is made from
  the sites' telemetry of the step before (band `n_min … n_max` in kW and energy still needed), and each site
  follows its split for the next control step (its share of the curve beyond it);
- portfolio, in the lockstep: the split from the sites' bands of the very step.

One warm-up day, then `--days` reported: RMSE and squared error of the portfolio's power against its curve,
per simulation step; the sites' deadline misses. With several seed sets, each set's RMSE by mode and its paired
difference from fixed shares, then their mean.

Measured (greedy, the defaults; docs/design.md §8.2), RMSE kW. `--seed 1`: fixed shares 11.91, one step late 11.40
(15.53 with the split before: it asked a site out of reach for its old least), in the lockstep 11.56 (12.27).
One step late − fixed, paired per seed set (no deadline missed in any run):

    --seeds 100,104,108,112,116,120,124,128,132,136,140,144 (tuning): −0.46 ± 0.13, better in 11 of 12 (before +2.48)
    --seeds 1,5,9,13,17,21,25,29,33,37,41,45 (reported):            −0.52 ± 0.20, better in 9 of 12 (before +1.99)
        −0.51 −0.53 +0.47 +0.09 −1.24 −1.63 −0.81 −0.08 −0.61 −1.18 −0.73 +0.56
    the same, --curve ramp: +0.44 ± 0.21, better in 3 of 12 (tuning +0.46): no better than fixed shares there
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

MODES = (("fixed", "fixed shares"), ("late", "portfolio, one step late"), ("lockstep", "portfolio, in the lockstep"))


def _bands(decisions: list[Decision]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    bands = np.array([band_kw(d.sets, d.view) for d in decisions])
    need = np.array([float(d.select(("need_kwh",))[0]) for d in decisions])
    return bands[:, 0], bands[:, 1], need


def run(configs: list[Config], policy: str, days: int, mode: str,
        curve_case: Case = Case.load) -> tuple[np.ndarray, np.ndarray, int]:
    """(portfolio kW per step, the portfolio's curve per step, deadline misses) over `days` whole days."""
    sims = [FleetSim(c, Case.load) for c in configs]
    pols = [make_policy(policy) for _ in sims]
    for p, c in zip(pols, configs, strict=True):
        p.reset(c, Case.load)
    decisions = [s.reset() for s in sims]
    t = configs[0].time
    step_s, spc, epoch = t.control_step_min * 60.0, t.steps_per_control, t.calendar().epoch_s
    # Every site's own curve over the run; the portfolio buys the sum of theirs (or of their ramp curves), and a
    # fixed share is a site's part of the expected energy.
    own = np.array([simulated_reference(c, Case.load, 0, days + 1)[2] for c in configs])
    bought = own if curve_case is Case.load else np.array(
        [simulated_reference(c, curve_case, 0, days + 1)[2] for c in configs])
    curve = bought.sum(axis=0)
    shares = fixed_shares(own.sum(axis=1))

    def base() -> None:  # every site's fixed share of the curve, over the run (a site's own curve: case 0)
        if curve_case is not Case.load:  # (a new day hands each simulated site its own curve again)
            for s, share in zip(sims, shares, strict=True):
                s.curve.put(epoch, step_s / spc, share * curve)

    def split(c: int, basis: list[Decision]) -> None:  # control step c's portfolio kW over the sites
        share = split_kw(float(curve[c * spc:(c + 1) * spc].mean()), *_bands(basis), shares)
        for s, kw in zip(sims, share, strict=True):
            s.curve.put(epoch + c * step_s, step_s, [kw])

    base()
    decisions = [s.redecide() for s in sims]
    for c in range(control_steps(configs[0], days)):
        basis = decisions  # step c's: what the sites' telemetry of step c says
        if mode == "lockstep":  # the split of step c from step c's own bands, then decided again on it
            split(c, basis)
            decisions = [s.redecide() for s in sims]
        elif mode == "late":  # step c+1's split from step c's telemetry, there before step c+1 is decided
            split(c + 1, basis)
        out = [s.step(p.act(d)) for s, p, d in zip(sims, pols, decisions, strict=True)]
        decisions = [o[0] for o in out]
        if any("day_summary" in o[2] for o in out):  # a new day's curve went in over it
            base()
            if mode == "late":
                split(c + 1, basis)
            decisions = [s.redecide() for s in sims]
    fleet = sum(s.records.trace_columns()["fleet_kw"] for s in sims)
    misses = sum(sum(d.deadline_misses for d in s.days) for s in sims)
    return fleet, curve[: fleet.size], misses


def measure(sizes: list[int], seed: int, policy: str, days: int, mode: str,
            curve_case: Case = Case.load) -> tuple[float, float, int]:
    """(RMSE kW, kW² a day, deadline misses) of one seed set over the `days` after the warm-up day."""
    configs = [Config(seed=seed + i).with_fleet_size(n) for i, n in enumerate(sizes)]
    fleet, ref, misses = run(configs, policy, days + 1, mode, curve_case)
    err = (fleet - ref)[configs[0].time.steps_per_day:]
    return float(np.sqrt(np.mean(err ** 2))), float(np.sum(err ** 2) / days), misses


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--evs", default="30,60,100,20", help="EVs of each site, comma-separated")
    ap.add_argument("--days", type=int, default=2, help="days reported, after one warm-up day")
    ap.add_argument("--seed", type=int, default=1, help="the seed set: the sites' seeds seed, seed+1, …")
    ap.add_argument("--seeds", default=None, help="several seed sets, comma-separated (e.g. 1,5,9): each set's "
                    "RMSE and its paired difference from fixed shares")
    ap.add_argument("--curve", choices=("load", "ramp"), default="load",
                    help="the portfolio's curve: the sum of the sites' own (load) curves, or of their ramp curves")
    ap.add_argument("--policy", default="greedy")
    args = ap.parse_args()
    sizes = [int(x) for x in args.evs.split(",")]
    curve_case = Case.load if args.curve == "load" else Case.ramp
    seeds = [int(x) for x in args.seeds.split(",")] if args.seeds else [args.seed]
    print(f"{len(sizes)} load sites of {args.evs} EVs, {args.curve} curve, {args.policy}, "
          f"days 1–{args.days} after a warm-up day")
    if len(seeds) == 1:
        print(f"seeds {seeds[0]}…")
        print(f"{'mode':<28} {'RMSE kW':>8} {'kW² a day':>12} {'misses':>7} {'s':>6}")
        for mode, label in MODES:
            t0 = time.perf_counter()
            rmse, sq, misses = measure(sizes, seeds[0], args.policy, args.days, mode, curve_case)
            print(f"{label:<28} {rmse:>8.2f} {sq:>12,.0f} {misses:>7} {time.perf_counter() - t0:>6.1f}")
        return
    print(f"{'seed set':>8} " + " ".join(f"{m:>9}" for m, _ in MODES) + f" {'late−fixed':>11} {'lock−fixed':>11}"
          f" {'misses':>8}")
    rows = []
    for seed in seeds:
        res = [measure(sizes, seed, args.policy, args.days, mode, curve_case) for mode, _ in MODES]
        r = [x[0] for x in res]
        rows.append(r)
        print(f"{seed:>8} " + " ".join(f"{x:>9.2f}" for x in r) + f" {r[1] - r[0]:>+11.2f} {r[2] - r[0]:>+11.2f}"
              f" {'/'.join(str(x[2]) for x in res):>8}")
    a = np.array(rows)
    late, lock = a[:, 1] - a[:, 0], a[:, 2] - a[:, 0]
    print(f"{'mean':>8} " + " ".join(f"{x:>9.2f}" for x in a.mean(axis=0)) + f" {late.mean():>+11.2f}"
          f" {lock.mean():>+11.2f}")
    print(f"late better than fixed in {int(np.sum(late < 0))} of {len(seeds)} sets, worse in {int(np.sum(late > 0))}")


if __name__ == "__main__":
    main()
