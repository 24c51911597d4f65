"""How the driver model's planning quantiles were chosen (docs/design.md §9.7), on tuning weeks only.

    python benchmarks/tune_drivers.py [--file F] [--train-start D] [--train-days N] [--weeks D1,D2,…] [--out DIR]

Trains evfleet's learner on a replay of `--train-days` days from `--train-start` (with the cross-fitted driver
model, once per candidate, and once on declared departures), then runs, on each evaluated week (`--weeks`: the
Sundays before them; the Sunday is the warm-up day, Monday to Friday are reported), every candidate
(`drivers.quantile`, `drivers.priority_quantile`) with greedy, MPC and the learner, and the declared
baselines, and the all-knowing on/off oracle: its own schedule and its count per control step replayed with
least-laxity dispatch (how much a count policy could gain at all), and its schedule when every early leaver must
get what charging at once would give him (`horizon_for(early_targets=True)`: the least tracking error that
serving early leavers costs a controller that knew everything). Prints per candidate the paired figures the
issue judges by — the left-early gap closed (between greedy on declared departures and charging at once) and
the tracking error on the day-ahead curve as a multiple of greedy's and MPC's on declared departures and of
greedy's and MPC's with the same driver model — and writes them to `OUT/tune_drivers.json` and `.md`. Also
greedy with a perfect driver model (`common.yardstick.hindsight`): planning with the real departures, and
ranking by them only (what "who" alone could give); and the MPC planning with them and with the arrivals the
driver model expects (`mpc+drivers` always plans for those: `Decision.arrivals_kwh`). `--fleet` sets fleet
settings, e.g. `{"sessions_profile": "at_once"}` (the day-ahead curve's profile). The defaults tune on the summer
2019 Caltech file (bundled), never on the 2020 file the results are reported on.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.control.registry import make_policy  # noqa: E402
from common.learn.drivers import CrossFitted, fit_site_model  # noqa: E402
from common.learn.fqi import FittedQIteration, FQIPolicy, learner_params  # noqa: E402
from common.learn.training import train  # noqa: E402
from common.model.bundled import CALTECH_SESSIONS_2019  # noqa: E402
from common.model.config import Case, Config, ConfigError, parse_config  # noqa: E402
from common.model.sessions import build_replay, resolve_sessions  # noqa: E402
from common.yardstick.hindsight import KnownStays  # noqa: E402
from common.yardstick.oracle import OraclePolicy, solve_oracle  # noqa: E402
from common.yardstick.run import WARMUP_DAYS, run_policy  # noqa: E402
from common.yardstick.sessions import horizon_for, oracle_drivers  # noqa: E402

TUNING_FILE = CALTECH_SESSIONS_2019  # the summer 2019 Caltech file, bundled: never the 2020 one results are reported on
WEEKS = ("2019-06-30", "2019-07-07", "2019-07-14", "2019-07-21", "2019-07-28", "2019-08-04", "2019-08-11",
         "2019-08-18", "2019-08-25")
CANDIDATES = ((0.95, 0.1), (0.5, None), (0.3, None), (0.3, 0.05), (0.2, 0.05), (0.15, 0.05), (0.1, 0.05), (0.1, None))
REPORTED_DAYS = 5


def config_for(path: Path, start: str, seed: int, quantile: float | None = None,
               priority: float | None = None, fleet: dict | None = None) -> Config:
    """The replay of `path` from `start` (`fleet`: fleet settings over the defaults, `--fleet`)."""
    data = Config().model_dump(mode="json")
    data["seed"] = seed
    data["fleet"] |= (fleet or {}) | {"source": "sessions", "sessions_file": str(path), "sessions_start": start}
    if quantile is not None:
        data["drivers"] = {"quantile": quantile, "priority_quantile": priority}
    return resolve_sessions(parse_config(data))


def figures(run) -> tuple[float, float]:
    """(squared tracking error over the reported days, left-early shortfall kWh)."""
    return float(-run.reward.sum()), float(run.drivers["left_early_kwh"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--file", type=Path, default=TUNING_FILE)
    ap.add_argument("--train-start", default="2019-05-01")
    ap.add_argument("--train-days", type=int, default=60)
    ap.add_argument("--weeks", default=",".join(WEEKS))
    ap.add_argument("--case", default="load")
    ap.add_argument("--seed", type=int, default=100, help="training seed (evaluation: + 1000)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "sessions")
    ap.add_argument("--candidates", default=None, help="quantile/priority pairs, e.g. 0.2/0.05,0.3/none "
                    "(default: the grid of the published run)")
    ap.add_argument("--learner", default="{}", help="JSON of FittedQIteration parameters (e.g. trust margin)")
    ap.add_argument("--epochs", type=int, default=1, help="passes over the training days (the sessions replay "
                    "does not depend on the controller, so a site can replay its history more than once)")
    ap.add_argument("--fleet", default="{}", help='JSON of fleet settings, e.g. {"sessions_profile": "at_once"}')
    args = ap.parse_args()
    try:
        fleet = json.loads(args.fleet)
        if not isinstance(fleet, dict):
            raise ValueError("not a JSON object")
    except ValueError as exc:
        sys.exit(f"tune_drivers: --fleet {args.fleet!r} is not a JSON object of fleet settings ({exc})")
    candidates = CANDIDATES
    if args.candidates:
        try:
            candidates = tuple((float(q), None if p.lower() == "none" else float(p))
                               for q, p in (c.split("/") for c in args.candidates.split(",")))
        except ValueError:
            sys.exit(f"tune_drivers: --candidates {args.candidates!r}: give quantile/priority pairs, "
                     "e.g. 0.2/0.05,0.3/none")
    try:
        extra = learner_params(args.learner, "--learner")
    except ValueError as exc:
        sys.exit(f"tune_drivers: {exc}")
    if not args.file.is_file():
        sys.exit(f"tune_drivers: {args.file} does not exist")
    case = Case(args.case)
    weeks = args.weeks.split(",")
    t0 = time.time()
    try:
        base = config_for(args.file, args.train_start, args.seed, fleet=fleet)
    except ConfigError as exc:
        sys.exit(f"tune_drivers: --fleet {args.fleet!r}: {exc}")
    history = build_replay(base).history
    assert history is not None
    declared = train(base, case, args.train_days, FittedQIteration(random_state=args.seed, **extra),
                     epochs=args.epochs).model.q_function()
    learned = {}
    for q, qp in candidates:
        tc = config_for(args.file, args.train_start, args.seed, q, qp, fleet=fleet)
        learner = FittedQIteration(random_state=args.seed, driver_features=True, **extra)
        learned[(q, qp)] = train(tc, case, args.train_days, learner, drivers=CrossFitted(tc, history, args.train_days),
                                 epochs=args.epochs).model.q_function()
        print(f"trained the learner for quantile {q}, priority {qp} ({time.time() - t0:.0f} s)", flush=True)
    rows: dict[str, dict] = {}
    for week in weeks:
        ec = config_for(args.file, week, args.seed + 1000, fleet=fleet)
        eh = build_replay(ec).history
        assert eh is not None
        per = {n: figures(run_policy(ec, case, make_policy(n), REPORTED_DAYS, n, False))
               for n in ("greedy", "mpc", "uncontrolled")}
        per["fqi"] = figures(run_policy(ec, case, FQIPolicy(declared), REPORTED_DAYS, "fqi", False))
        model = fit_site_model(ec, eh, 0.0)
        g_err, g_left = per["greedy"]
        gap = g_left - per["uncontrolled"][1]
        for q, qp in candidates:
            cc = config_for(args.file, week, args.seed + 1000, q, qp, fleet=fleet)
            key = f"{q}/{qp}"
            runs = {n: figures(run_policy(cc, case, pol, REPORTED_DAYS, n, False, model)) for n, pol in (
                ("greedy+drivers", make_policy("greedy")), ("mpc+drivers", make_policy("mpc")),
                ("fqi+drivers", FQIPolicy(learned[(q, qp)])))}
            for n, (e, left) in runs.items():
                r = rows.setdefault(key, {}).setdefault(n, {"tracking_vs_greedy": [], "gap_closed": [],
                                                            "tracking_vs_mpc": [], "tracking_vs_same": []})
                r["tracking_vs_greedy"].append(e / g_err)
                r["tracking_vs_mpc"].append(e / per["mpc"][0])
                r["gap_closed"].append((g_left - left) / gap if gap > 0 else None)
            f = runs["fqi+drivers"][0]
            rows[key]["fqi+drivers"]["tracking_vs_same"].append(
                f / min(runs["greedy+drivers"][0], runs["mpc+drivers"][0]))
        # A perfect driver model, with greedy's count rule: planning with the real departures, and ranking by them
        # with the count planned on the declared ones (what "who" alone could give).
        for name, who_only, q in (("greedy, real departures", False, 0.5), ("greedy, real departures ranking only",
                                                                              True, 0.95)):
            kc = config_for(args.file, week, args.seed + 1000, q, 0.1, fleet=fleet)
            per[name] = figures(run_policy(kc, case, make_policy("greedy"), REPORTED_DAYS, name, False,
                                           KnownStays(eh.take(np.flatnonzero(eh.replayed)), model, who_only)))
        # And the MPC planning with them, for the arrivals the driver model expects (not the day's own): what the
        # best departures are worth to a controller that plans ahead without knowing the day.
        kc = config_for(args.file, week, args.seed + 1000, 0.5, None, fleet=fleet)
        per["mpc, real departures"] = figures(run_policy(kc, case, make_policy("mpc"), REPORTED_DAYS, "mpc", False,
                                                         KnownStays(eh.take(np.flatnonzero(eh.replayed)), model)))
        # The all-knowing on/off oracle: its own schedule, and its count of charging EVs per control step replayed
        # with least-laxity dispatch (what a count policy could do if it knew everything).
        solution = solve_oracle(ec, case, WARMUP_DAYS + REPORTED_DAYS, on_off=True,
                                horizon=horizon_for(ec, case, WARMUP_DAYS + REPORTED_DAYS))
        per["oracle counts"] = figures(run_policy(ec, case, OraclePolicy(solution), REPORTED_DAYS, "o", False))
        decl = rows.setdefault("declared", {})
        for n in ("fqi", "mpc", "uncontrolled", "greedy, real departures", "greedy, real departures ranking only",
                  "mpc, real departures", "oracle counts"):
            r = decl.setdefault(n, {"tracking_vs_greedy": [], "gap_closed": []})
            r["tracking_vs_greedy"].append(per[n][0] / g_err)
            r["gap_closed"].append((g_left - per[n][1]) / gap if gap > 0 else None)
        # Its schedule, and the same program with every early leaver's request at his real departure (lowered to
        # what his station gives over the stay: what charging at once gives him): the least tracking error a
        # controller that knew everything could have while serving early leavers as charging at once does.
        serving = solve_oracle(ec, case, WARMUP_DAYS + REPORTED_DAYS, on_off=True,
                               horizon=horizon_for(ec, case, WARMUP_DAYS + REPORTED_DAYS, early_targets=True))
        for n, sol in (("oracle schedule", solution), ("oracle schedule serving early leavers", serving)):
            r = decl.setdefault(n, {"tracking_vs_greedy": [], "gap_closed": []})
            r["tracking_vs_greedy"].append(-float(np.sum(sol.reward_per_day[WARMUP_DAYS:])) / g_err)
            left = oracle_drivers(sol, ec, WARMUP_DAYS)["left_early_kwh"]
            r["gap_closed"].append((g_left - left) / gap if gap > 0 else None)
        print(f"week {week} done ({time.time() - t0:.0f} s)", flush=True)
    lines = [f"# Tuning the driver model's quantiles ({args.case} case)", "",
             f"`python benchmarks/tune_drivers.py` on {args.file.name}: trained on {args.train_days} days from "
             f"{args.train_start} (seed {args.seed}), evaluated on the weeks after the Sundays {', '.join(weeks)} "
             f"(warm-up Sunday, {REPORTED_DAYS} weekdays reported; evaluation seed {args.seed + 1000}). Paired per "
             "week: tracking error on the day-ahead curve over greedy's (declared departures), over MPC's, and "
             "(fqi+drivers) over the best of greedy+drivers and mpc+drivers; the left-early gap closed between "
             "greedy and charging at once. Mean over the weeks, [min, max].", "",
             "| quantile / priority | policy | tracking ÷ greedy | tracking ÷ MPC | ÷ best heuristic with drivers "
             "| gap closed |", "| --- | --- | --- | --- | --- | --- |"]

    def stat(v: list) -> str:
        a = np.array([x for x in v if x is not None], dtype=float)
        return "—" if not a.size else f"{a.mean():.2f} [{a.min():.2f}, {a.max():.2f}]"

    for key, per_policy in rows.items():
        for n, r in per_policy.items():
            lines.append(f"| {key} | {n} | {stat(r['tracking_vs_greedy'])} | {stat(r.get('tracking_vs_mpc', []))} | "
                         f"{stat(r.get('tracking_vs_same', []))} | {stat(r['gap_closed'])} |")
    lines += ["", f"Wall time {time.time() - t0:.0f} s."]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "tune_drivers.json").write_text(json.dumps({"settings": vars(args) | {"file": str(args.file),
                                                                                        "out": str(args.out)},
                                                            "rows": rows}, indent=2) + "\n")
    (args.out / "tune_drivers.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
