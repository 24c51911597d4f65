"""The feature study: which foresight features earn their place in evfleet's learner.

    python benchmarks/bench_features.py [--cases load ramp pv] [--seeds 100 101 102] [--days N]
                                        [--eval-days 5] [--variants full paper no_ref ...]
                                        [--params JSON] [--json FILE]

For every case and training seed (100 EVs, `Config(seed=S)`) it trains the default learner
(`FittedQIteration(random_state=S, **params)`) once per variant of its input:

- `full`: the full feature set (`features="evfleet"`, or the features `--params` names): the reference;
- `paper`: the paper's state only (`features="paper"`);
- `no_<group>`: the full set minus one group of foresight features (in `all_feature_names` order):
  load, ramp — `no_ref` (ref_next_h_kwh, ref_block_kwh, ref_day_kwh), `no_due` (due_block_kwh,
  due_1h_kwh, due_2h_kwh, due_4h_kwh), `no_need_room` (need_kwh, room_kwh); pv — `no_pv_latest`
  (pv_latest_kw), `no_clear_sky` (clear_sky_rest_kwh), `no_due` (due_1h/2h/4h_kwh), `no_need_room`;
- `with_forecast` (pv): the full set plus the optional `forecast_rest_kwh` (the MPC's forecast of the PV
  energy until midnight), which is in the state but not in the default set;
- `absolute_action`: the full set, without the action relative to greedy (`relative_action=False`).
- `no_post`: the full set, without the post-decision inputs (`post_decision=False`: the energy the action
  delivers this step and what it leaves of the need, room and due energies).

Each final Q acts greedily on the seed's held-out days (`evaluate` with seed S + 1000, day 0 dropped),
and myopic greedy runs on the same days. Printed per case and variant: the mean held-out figure (reward
per day for load and ramp, kW² a day, higher is better; PV utilisation for pv), its paired difference
to `full` per seed (> 0: the variant does better without what it lacks, so that part does not earn its
place) and to greedy per seed. `--params` (a JSON object of FittedQIteration parameters) applies to every
variant, so the study can run with tuned parameters; each variant then changes only its own part.

Tuning seeds only (≥ 100 by convention): the report seeds 0–2 are refused. A full run is heavy
(about a minute per training on the 2-core development machine; 3 cases × 7 variants × 3 seeds).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from common.control.state import OPTIONAL_FEATURES, all_feature_names
from common.learn.fqi import FittedQIteration, learner_params
from common.learn.training import evaluate, train
from common.model.config import Case, Config
from common.sim.records import DaySummary

HELD_OUT_OFFSET = 1000  # docs/design.md §7.4
PROTOCOL_DAYS = {Case.load: 75, Case.ramp: 75, Case.pv: 60}  # docs/design.md §6
REPORT_SEEDS = range(0, 3)

TRACKING_GROUPS: dict[str, tuple[str, ...]] = {
    "no_ref": ("ref_next_h_kwh", "ref_block_kwh", "ref_day_kwh"),
    "no_due": ("due_block_kwh", "due_1h_kwh", "due_2h_kwh", "due_4h_kwh"),
    "no_need_room": ("need_kwh", "room_kwh"),
}
PV_GROUPS: dict[str, tuple[str, ...]] = {
    "no_pv_latest": ("pv_latest_kw",),
    "no_clear_sky": ("clear_sky_rest_kwh",),
    "no_due": ("due_1h_kwh", "due_2h_kwh", "due_4h_kwh"),
    "no_need_room": ("need_kwh", "room_kwh"),
}
ALL_VARIANTS = ("full", "paper", *dict.fromkeys([*TRACKING_GROUPS, *PV_GROUPS]), "absolute_action", "no_post",
                "with_forecast")


def groups(case: Case) -> dict[str, tuple[str, ...]]:
    return PV_GROUPS if case is Case.pv else TRACKING_GROUPS


def variant_params(name: str, case: Case, base: dict) -> tuple[dict | None, str]:
    """The learner's parameters of variant `name` (None: it does not apply to `case`) and a note."""
    if name == "full":
        return dict(base), ""
    if name == "paper":
        return {**base, "features": "paper"}, ""
    if name == "absolute_action":
        return {**base, "relative_action": False}, ""
    if name == "no_post":
        return {**base, "post_decision": False}, ""
    if name == "with_forecast":
        if case is not Case.pv:
            return None, "a pv variant"
        full = set(FittedQIteration(**base).feature_names(case)) | set(OPTIONAL_FEATURES)
        return {**base, "features": tuple(n for n in all_feature_names(case) if n in full)}, ""
    group = groups(case).get(name)
    if group is None:
        return None, f"not a {case.value} variant"
    full = FittedQIteration(**base).feature_names(case)
    missing = [n for n in group if n not in all_feature_names(case)]
    kept = tuple(n for n in full if n not in group)  # the order of all_feature_names (via the full set)
    if len(kept) == len(full):
        return None, f"none of {list(group)} in the full set"
    note = f"absent from the state: {missing}" if missing else ""
    return {**base, "features": kept}, note


def held_out_figures(days: list[DaySummary]) -> dict:
    util = [d.pv_utilisation for d in days if d.pv_utilisation is not None]
    return {"held_out_reward": statistics.fmean(d.reward for d in days),
            "held_out_pv_utilisation": statistics.fmean(util) if util else None,
            "held_out_misses": sum(d.deadline_misses for d in days)}


def run_variant(case: Case, seed: int, days: int, eval_days: int, name: str, params: dict) -> dict:
    learner = FittedQIteration(**{**params, "random_state": seed})
    cfg = Config(seed=seed)
    t0 = time.perf_counter()
    result = train(cfg, case, days, learner)
    seconds = time.perf_counter() - t0
    held = evaluate(cfg.with_overrides(seed=seed + HELD_OUT_OFFSET), case, result.model, eval_days)
    return {"case": case.value, "variant": name, "seed": seed, "features": list(learner.feature_names(case)),
            "relative_action": learner.relative_action, "train_seconds": seconds, **held_out_figures(held)}


def run_greedy(case: Case, seed: int, eval_days: int) -> dict:
    held = evaluate(Config(seed=seed + HELD_OUT_OFFSET), case, None, eval_days, "greedy")
    return {"case": case.value, "variant": "greedy", "seed": seed, **held_out_figures(held)}


def metric(case: Case, row: dict) -> float:
    """The figure compared: reward per day (tracking) or PV utilisation in percent (pv)."""
    return 100.0 * row["held_out_pv_utilisation"] if case is Case.pv else row["held_out_reward"]


def mean_std(xs: list[float], fmt: str) -> str:
    if not xs:
        return "—"
    if len(xs) == 1:
        return format(xs[0], fmt)
    return f"{format(statistics.fmean(xs), fmt)} ± {format(statistics.stdev(xs), fmt.lstrip('+'))}"


def summarise(case: Case, rows: list[dict], seeds: list[int], variants: list[str],
              reference: str = "full") -> list[dict]:
    """Per variant: its figure per seed, paired against `reference` ("minus_full") and greedy on the same days."""
    by = {(r["variant"], r["seed"]): r for r in rows if r["case"] == case.value}
    out = []
    for v in [*variants, "greedy"]:
        sel = [s for s in seeds if (v, s) in by]
        if not sel:
            continue
        vals = {s: metric(case, by[(v, s)]) for s in sel}
        d_full = {s: vals[s] - metric(case, by[(reference, s)]) for s in sel if (reference, s) in by}
        d_greedy = {s: vals[s] - metric(case, by[("greedy", s)]) for s in sel if ("greedy", s) in by}
        out.append({"case": case.value, "variant": v, "n_features": len(by[(v, sel[0])].get("features", [])),
                    "metric": "pv_utilisation_pct" if case is Case.pv else "reward_per_day",
                    "mean": statistics.fmean(vals.values()),
                    "std": statistics.stdev(vals.values()) if len(vals) > 1 else 0.0,
                    "per_seed": vals, "minus_full": d_full, "minus_greedy": d_greedy,
                    "train_seconds": statistics.fmean(by[(v, s)]["train_seconds"] for s in sel)
                    if v != "greedy" else None,
                    "misses": sum(by[(v, s)]["held_out_misses"] for s in sel)})
    return out


def print_summary(case: Case, summary: list[dict], days: int, eval_days: int, seeds: list[int],
                  reference: str = "full") -> None:
    pv = case is Case.pv
    unit, fmt, dfmt = ("%", ".1f", "+.1f") if pv else ("", ",.0f", "+,.0f")
    what = "PV utilisation (%)" if pv else "reward per day (kW²)"
    print(f"\n{case.value}: {days} training days, seeds {seeds}, {eval_days} held-out days (seed + "
          f"{HELD_OUT_OFFSET}): held-out {what}; Δ in {'percentage points' if pv else 'kW² a day'}, > 0 better")
    print(f"{'variant':<16} {'feat':>4} {'mean ± std':>20} {f'Δ {reference}, per seed':>30} {f'Δ {reference}':>16} "
          f"{'Δ greedy, per seed':>30} {'Δ greedy':>16} {'train s':>8} {'miss':>5}")
    for s in summary:
        per_full = " ".join(format(d, dfmt) for d in s["minus_full"].values())
        per_greedy = " ".join(format(d, dfmt) for d in s["minus_greedy"].values())
        is_full, is_greedy = s["variant"] == reference, s["variant"] == "greedy"
        train_s = "" if s["train_seconds"] is None else f"{s['train_seconds']:.0f}"
        print(f"{s['variant']:<16} {s['n_features'] if not is_greedy else '':>4} "
              f"{mean_std(list(s['per_seed'].values()), fmt) + unit:>20} "
              f"{'' if is_full else per_full:>30} "
              f"{'' if is_full else mean_std(list(s['minus_full'].values()), dfmt):>16} "
              f"{'' if is_greedy else per_greedy:>30} "
              f"{'' if is_greedy else mean_std(list(s['minus_greedy'].values()), dfmt):>16} "
              f"{train_s:>8} {s['misses']:>5}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", choices=[c.value for c in Case], default=[c.value for c in Case])
    ap.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102], help="tuning seeds (never 0–2)")
    ap.add_argument("--days", type=int, default=None, help="training days; default the protocol's (75; pv 60)")
    ap.add_argument("--eval-days", type=int, default=5)
    ap.add_argument("--variants", nargs="+", choices=ALL_VARIANTS, default=list(ALL_VARIANTS),
                    help="variants to train ('full', the reference, always runs); those of another case are skipped")
    ap.add_argument("--params", default="{}", help="JSON object of FittedQIteration parameters for every variant")
    ap.add_argument("--json", default=None, help="also write every run's figures and the summaries to this file")
    args = ap.parse_args()
    if report := sorted(set(args.seeds) & set(REPORT_SEEDS)):
        ap.error(f"seeds {report} are report seeds: the feature study is tuning, use seeds ≥ 100")
    try:
        params = learner_params(args.params)
    except ValueError as exc:
        ap.error(str(exc))
    variants = ["full", *[v for v in dict.fromkeys(args.variants) if v != "full"]]
    rows: list[dict] = []
    summaries: list[dict] = []

    def dump() -> None:
        if args.json:
            with open(args.json, "w", encoding="utf-8") as f:
                json.dump({"args": vars(args), "rows": rows, "summary": summaries}, f, indent=2)

    for case in map(Case, args.cases):
        days = args.days or PROTOCOL_DAYS[case]
        plan: dict[str, dict] = {}
        notes: list[str] = []
        for v in variants:
            p, note = variant_params(v, case, params)
            if p is not None:
                plan[v] = p
            if note:
                notes.append(f"{v} {'skipped' if p is None else ''}: {note}".replace(" :", ":"))
        print(f"\n{case.value}: variants {list(plan)}" + (f" ({'; '.join(notes)})" if notes else ""))
        print(f"{'case':<5} {'variant':<16} {'seed':>5} {'feat':>4} {'train s':>8} {'held-out rew/day':>17} "
              f"{'PV util':>8} {'misses':>6}")
        for seed in args.seeds:
            for v in [*plan, "greedy"]:
                r = (run_greedy(case, seed, args.eval_days) if v == "greedy"
                     else run_variant(case, seed, days, args.eval_days, v, plan[v]))
                rows.append(r)
                util = r["held_out_pv_utilisation"]
                train_s = f"{r['train_seconds']:.1f}" if "train_seconds" in r else ""
                print(f"{case.value:<5} {r['variant']:<16} {seed:>5} {len(r.get('features', [])) or '':>4} "
                      f"{train_s:>8} {r['held_out_reward']:>17,.1f} "
                      f"{'' if util is None else f'{100 * util:.1f}%':>8} {r['held_out_misses']:>6}", flush=True)
                dump()
        summary = summarise(case, rows, args.seeds, list(plan))
        summaries.extend(summary)
        print_summary(case, summary, days, args.eval_days, args.seeds)
        dump()


if __name__ == "__main__":
    main()
