"""Training speed and quality: evfleet's default learner against the paper's algorithm (`--exact-paper`).

    python benchmarks/bench_train.py [--case load] [--days 75] [--seeds 0 1 2] [--eval-days 5]
                                     [--exact-regressor random_forest|extra_trees] [--no-exact]
                                     [--params JSON] [--json FILE]

For every seed (100 EVs, `Config(seed=S)`) it trains, on the same simulated days, the default learner
(`FittedQIteration(random_state=S)`: the residual Q = r̂ + C, foresight features, the action window,
exploring around the incumbent, warm start and frozen tree structure) and the paper's algorithm
(`FittedQIteration.paper(random_state=S)`: Q itself regrown K times a day from Q⁰ = 0 on the paper's
state, uniform exploration, its random forest; `--exact-regressor extra_trees` gives it the default's
regressor, to separate the algorithm's cost from the regressor's). The two alternate which goes first
from seed to seed, so that a drift in the machine's load does not always favour the same one.

Then each final Q-function acts greedily on the same held-out days (`evaluate` with seed S + 1000:
other EVs, other trips and weather; day 0 dropped), beside myopic greedy on those days. It prints
one row per seed and learner (train s: wall time of `train`, fit s: the refits alone, held-out reward
per day, PV utilisation in the PV case, deadline misses) and a summary: the speed-up exact / default
per seed (both measured in this run: the machine is shared, absolute seconds move), its mean ± std,
and the paired held-out differences per seed (default − greedy, exact − greedy, default − exact).
Higher is better for every reward. The report seeds are 0–2 (the default); tuning runs use ≥ 100.
The exact run takes ~20–25 minutes per seed of case 0 on the 2-core development machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from common.learn.fqi import FittedQIteration, learner_params
from common.learn.training import evaluate, train
from common.model.config import Case, Config
from common.sim.records import DaySummary

HELD_OUT_OFFSET = 1000  # docs/design.md §7.4
PROTOCOL_DAYS = {Case.load: 75, Case.ramp: 75, Case.pv: 60}  # docs/design.md §6


def held_out_figures(days: list[DaySummary]) -> dict:
    """Mean reward per held-out day, mean PV utilisation (PV case) and the deadline misses."""
    util = [d.pv_utilisation for d in days if d.pv_utilisation is not None]
    return {"held_out_reward": statistics.fmean(d.reward for d in days),
            "held_out_pv_utilisation": statistics.fmean(util) if util else None,
            "held_out_misses": sum(d.deadline_misses for d in days)}


def run_learner(case: Case, days: int, seed: int, learner: FittedQIteration, label: str, eval_days: int) -> dict:
    """Train `learner` on seed `seed` and evaluate its final Q on the held-out days."""
    cfg = Config(seed=seed)
    t0 = time.perf_counter()
    result = train(cfg, case, days, learner)
    seconds = time.perf_counter() - t0
    held = evaluate(cfg.with_overrides(seed=seed + HELD_OUT_OFFSET), case, result.model, eval_days)
    fit = sum(e.fit_seconds for e in result.log)
    return {"case": case.value, "seed": seed, "learner": label, "regressor": learner.regressor,
            "params": learner.model_params(), "days": days, "train_seconds": seconds, "fit_seconds": fit,
            "act_sim_seconds": seconds - fit, "transitions": result.log[-1].n_transitions,
            "last_training_day_reward": result.log[-1].reward, **held_out_figures(held)}


def run_greedy(case: Case, seed: int, eval_days: int) -> dict:
    held = evaluate(Config(seed=seed + HELD_OUT_OFFSET), case, None, eval_days, "greedy")
    return {"case": case.value, "seed": seed, "learner": "greedy", **held_out_figures(held)}


def mean_std(xs: list[float], fmt: str = ",.1f") -> str:
    if not xs:
        return "—"
    if len(xs) == 1:
        return format(xs[0], fmt)
    return f"{format(statistics.fmean(xs), fmt)} ± {format(statistics.stdev(xs), fmt.lstrip('+'))}"


def _util(r: dict) -> str:
    u = r.get("held_out_pv_utilisation")
    return "" if u is None else f"{100 * u:.1f}%"


def print_row(r: dict) -> None:
    secs = f"{r['train_seconds']:>9.1f} {r['fit_seconds']:>9.1f}" if "train_seconds" in r else f"{'':>9} {'':>9}"
    print(f"{r['seed']:>5} {r['learner']:<12} {secs} {r['held_out_reward']:>16,.1f} {_util(r):>7} "
          f"{r['held_out_misses']:>6}", flush=True)


def summarise(rows: list[dict], seeds: list[int], learners: list[str]) -> dict:
    by = {(r["seed"], r["learner"]): r for r in rows}
    out: dict = {"seeds": seeds, "learners": {}}
    for lab in [*learners, "greedy"]:
        sel = [by[(s, lab)] for s in seeds if (s, lab) in by]
        out["learners"][lab] = {k: [r[k] for r in sel if r.get(k) is not None]
                                for k in ("train_seconds", "fit_seconds", "held_out_reward",
                                          "held_out_pv_utilisation", "held_out_misses")}
    paired: dict = {}
    pairs = [("default", "greedy"), ("exact", "greedy"), ("default", "exact")]
    have = {*learners, "greedy"}
    for a, b in pairs:
        if a in have and b in have:
            paired[f"{a}-{b}"] = {s: by[(s, a)]["held_out_reward"] - by[(s, b)]["held_out_reward"] for s in seeds}
            if all(by[(s, x)].get("held_out_pv_utilisation") is not None for s in seeds for x in (a, b)):
                paired[f"{a}-{b}_pv_utilisation"] = {
                    s: by[(s, a)]["held_out_pv_utilisation"] - by[(s, b)]["held_out_pv_utilisation"] for s in seeds}
    out["paired"] = paired
    if "exact" in learners:
        out["speedup_train"] = {s: by[(s, "exact")]["train_seconds"] / by[(s, "default")]["train_seconds"]
                                for s in seeds}
        out["speedup_fit"] = {s: by[(s, "exact")]["fit_seconds"] / by[(s, "default")]["fit_seconds"]
                              for s in seeds}
    return out


def print_summary(summary: dict, case: Case, days: int, eval_days: int, exact_regressor: str) -> None:
    seeds = summary["seeds"]
    print(f"\n{case.value} case, {days} training days, 100 EVs, seeds {seeds}, "
          f"{eval_days} held-out days (seed + {HELD_OUT_OFFSET}); mean ± std over seeds")
    print(f"{'learner':<12} {'train s':>18} {'fit s':>18} {'held-out reward/day':>24} {'PV util.':>14}")
    for lab, f in summary["learners"].items():
        util = [100 * u for u in f["held_out_pv_utilisation"]]
        print(f"{lab:<12} {mean_std(f['train_seconds']):>18} {mean_std(f['fit_seconds']):>18} "
              f"{mean_std(f['held_out_reward']):>24} {(mean_std(util) + '%') if util else '':>14}")
    if "speedup_train" in summary:
        tr, fi = summary["speedup_train"], summary["speedup_fit"]
        print(f"\nspeed-up exact ({exact_regressor}) / default, per seed: train "
              + ", ".join(f"{s}: {tr[s]:.1f}×" for s in seeds) + f"  →  {mean_std(list(tr.values()))}×")
        print("                                            fit   "
              + ", ".join(f"{s}: {fi[s]:.1f}×" for s in seeds) + f"  →  {mean_std(list(fi.values()))}×")
    print("\npaired held-out differences per seed (reward per day; > 0: the first is better)")
    for name, diffs in summary["paired"].items():
        unit = "pp" if name.endswith("_pv_utilisation") else ""
        scale = 100.0 if unit else 1.0
        cells = ", ".join(f"{s}: {scale * d:+,.1f}{unit}" for s, d in diffs.items())
        wins = sum(d > 0 for d in diffs.values())
        print(f"  {name:<30} {cells}  →  {mean_std([scale * d for d in diffs.values()], '+,.1f')}{unit} "
              f"({wins}/{len(diffs)} seeds > 0)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=[c.value for c in Case], default="load")
    ap.add_argument("--days", type=int, default=None, help="training days; default the protocol's (75; pv 60)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds (report seeds: 0–2)")
    ap.add_argument("--eval-days", type=int, default=5)
    ap.add_argument("--no-exact", action="store_true", help="time the default learner only")
    ap.add_argument("--exact-regressor", choices=["random_forest", "extra_trees"], default="random_forest",
                    help="the exact-paper run's regressor (extra_trees: the algorithm's cost without the regressor's)")
    ap.add_argument("--params", default="{}", help="JSON of FittedQIteration parameters for the default learner")
    ap.add_argument("--json", default=None, help="also write every run's figures and the summary to this file")
    args = ap.parse_args()
    case = Case(args.case)
    days = args.days or PROTOCOL_DAYS[case]
    try:
        params = learner_params(args.params)
    except ValueError as exc:
        ap.error(str(exc))
    learners = ["default"] if args.no_exact else ["default", "exact"]
    rows: list[dict] = []
    summary: dict = {}

    def dump() -> None:
        if args.json:
            with open(args.json, "w", encoding="utf-8") as f:
                json.dump({"args": vars(args), "rows": rows, "summary": summary}, f, indent=2, default=str)

    print(f"{'seed':>5} {'learner':<12} {'train s':>9} {'fit s':>9} {'held-out rew/day':>16} {'PV util':>7} "
          f"{'misses':>6}")
    for i, seed in enumerate(args.seeds):
        make = {"default": lambda s=seed: FittedQIteration(**{**params, "random_state": s}),
                "exact": lambda s=seed: FittedQIteration.paper(regressor=args.exact_regressor, random_state=s)}
        order = learners if i % 2 == 0 else learners[::-1]
        for lab in order:
            rows.append(run_learner(case, days, seed, make[lab](), lab, args.eval_days))
            print_row(rows[-1])
            dump()
        rows.append(run_greedy(case, seed, args.eval_days))
        print_row(rows[-1])
        dump()
    summary = summarise(rows, args.seeds, learners)
    print_summary(summary, case, days, args.eval_days, args.exact_regressor)
    dump()


if __name__ == "__main__":
    main()
