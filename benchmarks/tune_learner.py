"""The tuning behind evfleet's learner's defaults: each one moved down and up, paired against the defaults.

    python benchmarks/tune_learner.py [--cases load ramp pv] [--seeds 100 101 102] [--days N] [--eval-days 5]
                                      [--variants default leaf_2 ...] [--out DIR]

The defaults under test (`FittedQIteration()`, docs/design.md §7.6): `min_samples_leaf` 5, `max_features` 0.5,
new trees every `regrow_days` = 2 days (the leaves refreshed in between), exploration `explore_width` ±2 EVs
around the incumbent, and the PV case's deviation margin 8 kW·steps (`DEFAULT_MARGIN`: keep greedy's action
unless the best beats it by more). Each variant moves one of them and keeps the rest:

- `leaf_2`, `leaf_10`; `max_features_0.3`, `max_features_1.0`; `regrow_1` (new trees every day), `regrow_4`;
  `width_1`, `width_4`; PV only: `margin_0` (the plain argmax), `margin_4`, `margin_16`.

For every case and tuning seed (100 EVs, `Config(seed=S)`, the protocol's 75 / 75 / 60 training days) it trains
the defaults and every variant, lets each final Q act greedily on the seed's held-out days (seed + 1000, after a
warm-up day) beside myopic greedy on the same days, and prints per variant the mean held-out figure (reward per
day in kW², higher is better; PV utilisation in %), its paired difference to the defaults per seed (> 0: the
variant does better) and to greedy (bench_features.py's table). Writes `OUT/tune_learner.json` (every run) and
`OUT/tune_learner.md` (the tables, the command, the wall time).

Tuning seeds only (≥ 100): the report seeds 0–2 are refused, so the defaults are never chosen on the days they
are reported on. One training takes 15–60 s on the 2-core development machine: 3 cases × 10–12 runs × 3 seeds is
about 1.5 h; the recorded run's size is in its file.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_features import PROTOCOL_DAYS, REPORT_SEEDS, print_summary, run_greedy, run_variant, summarise

from common.learn.fqi import FittedQIteration
from common.model.config import Case

DEFAULT = "default"
# name → (the FittedQIteration parameter it moves, its value, the cases it applies to)
VARIANTS: dict[str, tuple[str, object, tuple[Case, ...]]] = {
    "leaf_2": ("min_samples_leaf", 2, tuple(Case)), "leaf_10": ("min_samples_leaf", 10, tuple(Case)),
    "max_features_0.3": ("max_features", 0.3, tuple(Case)), "max_features_1.0": ("max_features", 1.0, tuple(Case)),
    "regrow_1": ("regrow_days", 1, tuple(Case)), "regrow_4": ("regrow_days", 4, tuple(Case)),
    "width_1": ("explore_width", 1, tuple(Case)), "width_4": ("explore_width", 4, tuple(Case)),
    "margin_0": ("deviation_margin", 0.0, (Case.pv,)), "margin_4": ("deviation_margin", 4.0, (Case.pv,)),
    "margin_16": ("deviation_margin", 16.0, (Case.pv,)),
}


def defaults() -> dict:
    """The defaults under test, as `FittedQIteration` has them."""
    d = FittedQIteration()
    return {"min_samples_leaf": d.min_samples_leaf, "max_features": d.max_features, "regrow_days": d.regrow_days,
            "explore_width": d.explore_width, "deviation_margin": d.deviation_margin}


def plan(case: Case, names: list[str]) -> dict[str, dict]:
    """The learner's parameters of every variant that applies to `case` (the defaults first)."""
    out: dict[str, dict] = {DEFAULT: {}}
    for name in names:
        param, value, cases = VARIANTS[name]
        if case in cases:
            out[name] = {param: value}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", choices=[c.value for c in Case], default=[c.value for c in Case])
    ap.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102], help="tuning seeds (never 0–2)")
    ap.add_argument("--days", type=int, default=None, help="training days; default the protocol's (75; pv 60)")
    ap.add_argument("--eval-days", type=int, default=5)
    ap.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS),
                    help="variants to train beside the defaults (those of another case are skipped)")
    ap.add_argument("--out", type=Path, default=Path("out/tune_learner"))
    args = ap.parse_args()
    if report := sorted(set(args.seeds) & set(REPORT_SEEDS)):
        ap.error(f"seeds {report} are report seeds: tuning runs on seeds ≥ 100")
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    rows: list[dict] = []
    summaries: list[dict] = []
    tables: list[str] = []
    command = "python benchmarks/tune_learner.py " + " ".join(sys.argv[1:])
    for case in map(Case, args.cases):
        days = args.days or PROTOCOL_DAYS[case]
        variants = plan(case, args.variants)
        print(f"\n{case.value}: {list(variants)}", flush=True)
        for seed in args.seeds:
            for name, params in [*variants.items(), ("greedy", None)]:
                r = (run_greedy(case, seed, args.eval_days) if params is None
                     else {**run_variant(case, seed, days, args.eval_days, name, params), "params": params})
                rows.append(r)
                util = r["held_out_pv_utilisation"]
                print(f"{case.value:<5} {name:<17} seed {seed}: held-out reward/day {r['held_out_reward']:,.1f}"
                      + ("" if util is None else f", PV {100 * util:.2f}%")
                      + (f", trained in {r['train_seconds']:.0f} s" if "train_seconds" in r else ""), flush=True)
        summary = summarise(case, rows, args.seeds, list(variants), reference=DEFAULT)
        summaries.extend(summary)
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            print_summary(case, summary, days, args.eval_days, args.seeds, reference=DEFAULT)
        print(buf.getvalue(), flush=True)
        tables.append(buf.getvalue().strip("\n"))
    wall = time.time() - t0
    data = {"command": command, "defaults": defaults(), "variants": {n: list(v[:2]) for n, v in VARIANTS.items()},
            "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}, "rows": rows,
            "summary": summaries, "wall_seconds": wall}
    (args.out / "tune_learner.json").write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    md = [f"# Tuning the learner's defaults ({', '.join(args.cases)})", "", "```bash", command, "```", "",
          f"Defaults {json.dumps(defaults())} (`FittedQIteration()`; the margin `None` is the case's default, 8 "
          "in PV, 0 in load and ramp); each variant moves one of them. Tuning seeds "
          f"{', '.join(map(str, args.seeds))}, 100 EVs, {args.eval_days} held-out days (seed + 1000, after a warm-up "
          "day). Δ default: the variant minus the defaults on the same seed and days (> 0: the variant is better); "
          f"Δ greedy likewise against myopic greedy. Wall time {wall / 60:.0f} min.", "", "```", *tables, "```", ""]
    (args.out / "tune_learner.md").write_text("\n".join(md), encoding="utf-8")
    print(f"wrote {args.out / 'tune_learner.json'}, {args.out / 'tune_learner.md'} ({wall:.0f} s)")


if __name__ == "__main__":
    main()
