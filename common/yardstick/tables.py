"""Evaluations and reproductions as Markdown and JSON: `results.md`, `tables.md` and their JSON twins."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from common.model.config import Case
from common.yardstick.plots import plot_evaluation, plot_training_curves
from common.yardstick.run import WARMUP_DAYS, CaseEvaluation

# Table II's rows; `table_policy` names the policy each is measured on (the paper's learner and its snapshots).
TABLE_ROWS: tuple[tuple[str, str], ...] = (
    ("oracle", "Benchmark optimizer (continuous oracle)"), ("initial", "Initial phase (Q after day 0)"),
    ("day36", "After 36 days (Q after day 36)"), ("final", "Final performance (Q after the last day)"),
    ("greedy", "Myopic greedy (ours only)"), ("fqi", "evfleet's learner, final (ours only)"),
)
# The table of every controller, in this order (those a run has).
CONTROLLERS: tuple[tuple[str, str], ...] = (
    ("oracle", "continuous oracle (bound)"), ("oracle_on_off", "on/off oracle (bound of an on/off fleet)"),
    ("oracle_on_off_schedule", "on/off oracle's schedule, replayed"),
    ("mpc", "MPC (plugged EVs, reference / PV forecast ahead)"), ("greedy", "myopic greedy"),
    ("fqi", "FQI, evfleet's learner"), ("fqi_paper", "FQI, the paper's (random forest, --exact-paper)"),
    ("dqn", "DQN"), ("uncontrolled", "uncontrolled"), ("latest", "latest"), ("random", "random"),
)


def table_policy(key: str, mid: int) -> str:
    """The policy behind a row of Table II."""
    return {"initial": "fqi_paper_day0", "day36": f"fqi_paper_day{mid}", "final": "fqi_paper"}.get(key, key)


def _plural(n: int, what: str = "day") -> str:
    """`1 day`, `2 days` (and `1 held-out day`, `7 held-out days`)."""
    return f"{n} {what}" if n == 1 else f"{n} {what}s"


def _fmt(x: float | None, spec: str = ",.1f") -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


BOUND_ROWS = ("oracle", "oracle_on_off", "oracle_on_off_schedule")  # not contenders: what they are measured by


def split_rows(ev: CaseEvaluation) -> tuple[list, list]:
    """(the bounds in their order, the contenders best first: the reward, or PV utilisation in the PV case)."""
    bounds = [r for r in ev.rows if r.name in BOUND_ROWS]
    key = (lambda r: r.pv_utilisation_mean) if ev.case is Case.pv else (lambda r: r.reward_mean)
    contenders = sorted((r for r in ev.rows if r.name not in BOUND_ROWS),
                        key=lambda r: -math.inf if key(r) is None else key(r), reverse=True)
    return bounds, contenders


def is_tie(mean: float, std: float, n: int) -> bool:
    """A paired mean difference within its noise: |mean| ≤ 2 standard errors (std over the n days)."""
    return abs(mean) <= 2.0 * std / math.sqrt(max(n, 1))


def _row_cells(r, pv: bool, days: int) -> list[str]:
    cells = [r.name, f"{_fmt(r.reward_mean)} ± {_fmt(r.reward_std)}"]
    scale = 100.0 if pv else 1.0
    if pv:
        cells.append(f"{_fmt(r.pv_utilisation_mean, '.1%')} ± {_fmt(r.pv_utilisation_std, '.1%')}")
        cells.append(_fmt(r.share_of_oracle, ".1%"))
    else:
        cells.append("—" if r.on_off_multiple is None else f"{r.on_off_multiple:.2f}×")
    if r.name == "greedy":
        delta = "0"
    elif r.vs_greedy_mean is None:
        delta = "—"
    else:
        m, sd = scale * r.vs_greedy_mean, scale * r.vs_greedy_std
        delta = f"{m:+.2f} ± {sd:.2f}" if pv else f"{m:+,.0f} ± {sd:,.0f}"
        if r.name not in BOUND_ROWS and is_tie(m, sd, days):
            delta += " (tie)"
    return [*cells, delta, _fmt(r.forced_per_day), str(r.deadline_misses), _fmt(r.decision_ms, ".2f")]


def format_markdown(ev: CaseEvaluation) -> str:
    pv = ev.case is Case.pv
    unit = "kW·steps (Σ min(PV, P))" if pv else "kW² (−Σ (P_ref − P)²)"
    held_out, warmup = _plural(ev.days, "held-out day"), _plural(WARMUP_DAYS, "warm-up day")
    lines = [f"### Case {ev.case.value}: {held_out} (after {warmup}), seed {ev.seed}, {ev.n_evs} EVs", "",
             f"Reward per day in {unit}, mean ± std over the days. "
             + ("Share of the oracle: PV used as a share of the continuous oracle's. " if pv else
                "× on/off bound's error: squared tracking error as a multiple of the on/off oracle's (the "
                "optimum of the on/off program, the bound of an on/off fleet; the continuous oracle's error is "
                "≈ 0, so no ratio to it is given; lower is better). ")
             + "Δ greedy: the per-day difference to greedy on the same days, mean ± std over the days "
               f"({'PV utilisation, points' if pv else 'kW² per day'}; > 0 is better).", ""]
    head = ["policy", "reward / day", "PV utilisation" if pv else None,
            "share of oracle" if pv else "× on/off bound's error",
            "Δ greedy", "forced EV-steps / day", "deadline misses", "decision ms"]
    head = [h for h in head if h is not None]
    bounds, contenders = split_rows(ev)
    lines.append(f"Bounds, then the contenders best first. A Δ greedy within its noise (|mean| ≤ 2 std / √days, "
                 f"{_plural(ev.days, 'day')} here) is a tie. Decision ms: the median wall time of a decision.")
    for title, rows in (("Bounds", bounds), ("Contenders", contenders)):
        if rows:
            lines += ["", f"**{title}**", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
            lines += ["| " + " | ".join(_row_cells(r, pv, ev.days)) + " |" for r in rows]
    lines.append("")
    if ev.on_off_bound is not None:
        lines += on_off_lines(ev)
    lines.append(f"Oracle solve time {ev.oracle_seconds:.1f} s. Bound check (whole horizon, warm-up included): "
                 + ("OK, no policy above the continuous oracle." if not ev.bound_violations
                    else f"VIOLATED by {', '.join(ev.bound_violations)}."))
    lines += [f"Note: {n}" for n in ev.notes]
    if ev.drivers():  # a sessions replay (docs/design.md §9.6)
        from common.yardstick.sessions import drivers_markdown

        lines += ["", "Real drivers (the sessions that left on the reported days; shortfall against the requests: "
                      "left early = the driver left before the declared departure; controller = a stay within "
                      "reach at full power left short; unreachable = requested beyond the station over the whole "
                      "stay). The oracle knows the real departures; every other policy sees only the declared "
                      "ones, and `+drivers` plans with a driver model's departures too (never later than "
                      "declared). Gap closed: the share of the left-early shortfall between greedy and charging at "
                      "once that the policy closes.", "", drivers_markdown(ev.drivers())]
    if ev.driver_calibration is not None:
        from common.yardstick.sessions import calibration_markdown

        lines += ["", calibration_markdown(ev.driver_calibration)]
    return "\n".join(lines) + "\n"


def _gap(b: dict) -> str:
    if b["mip_gap"] is None:
        return "MIP gap unknown (no dual bound)"
    if b["mip_gap"] == 0.0 and b["status"] == "optimal":
        return f"MIP gap 0: the network LP's optimum is integral (largest fractionality {b['max_fractionality']:.1g})"
    return f"MIP gap {b['mip_gap']:.2%} ({b['status']})"


def _continuous(gap: float | None) -> str:
    """Where the on/off program's optimum lies against the continuous oracle's."""
    if gap is None or gap >= 0:
        return f"{_fmt(gap, ',.0f')} below the continuous bound"
    return (f"{_fmt(-gap, ',.0f')} above the continuous bound: its EVs draw P through the step that fills them, "
            "which no battery takes, so its own figures are not bounded by the continuous program (its replay is)")


def on_off_lines(ev: CaseEvaluation) -> list[str]:
    """What the on/off bound is, how well it is proved, and why its replayed schedule loses."""
    b = ev.on_off_bound
    assert b is not None
    pv = ev.case is Case.pv
    unit = "kW·steps of PV used" if pv else "kW²"
    lines = [f"On/off oracle (the bound of an on/off fleet): the on/off program's optimum is "
             f"{_fmt(b['objective'], ',.0f')} {unit} over the {b['horizon_days']}-day horizon (warm-up included), "
             f"{_gap(b)}; {_continuous(ev.oracle_on_off_gap)}. Its row is the program's "
             "own figures on the reported days (every EV on draws P for the step)."]
    r = b.get("replay")
    if r:
        head = (f"Its schedule replayed with the simulator's physics (`oracle_on_off_schedule`, one more row) reaches "
                f"{_fmt(r['replay_reward'], ',.0f')} against the program's {_fmt(r['model_reward'], ',.0f')} on the "
                f"reported days: at {r['short_steps']} of {r['steps']} steps an EV's last step to full takes less than "
                f"the full step the program counts ({_fmt(r['kwh_short'], ',.1f')} kWh short in all)")
        there = (f"on those steps the program has {_fmt(r['model_reward_short_steps'], ',.0f')} and the replay "
                 f"{_fmt(r['replay_reward_short_steps'], ',.0f')}, on every other step they are the same")
        if r["replay_reward"] < r["model_reward"] - 0.5:
            lines.append(f"{head}, and the schedule puts no other EV on to make it up; {there}. A policy that sees "
                         "the real draw (MPC, FQI) can beat the replay.")
        else:
            lines.append(f"{head}; {there}: here the part-steps cost the replay nothing.")
    if ev.above_on_off_bound:
        lines.append(f"Above the on/off bound over the horizon: {', '.join(ev.above_on_off_bound)}. The bound is of "
                     "the whole-step program; the part-steps that fill a battery lie outside it, and here they pay.")
    else:
        lines.append("On/off bound check (whole horizon): no row above it.")
    return lines


def write_evaluation(ev: CaseEvaluation, out: Path, plots: bool = True) -> list[Path]:
    """results.json, results.md and the figures into `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "results.json", out / "results.md"]
    paths[0].write_text(json.dumps(ev.as_dict(), indent=2) + "\n", encoding="utf-8")
    paths[1].write_text(format_markdown(ev), encoding="utf-8")
    if plots:
        paths += plot_evaluation(ev, out)
    return paths


# -- the reproduction's tables -----------------------------------------------------------------------
#
# `data["cases"][case]["rows"][policy][what]` is a list over the seeds, `what` one of "measure" (mean
# reward per held-out day, or PV utilisation), "on_off_multiple", "share_of_oracle", "vs_greedy" (the
# mean per-day difference to greedy), "forced_per_day", "misses" (see `common.yardstick.reproduce`).


def _spread(values: list[float], pct: bool) -> str:
    if not values:
        return "—"
    a = np.asarray(values, dtype=float)
    if a.size == 1:  # one seed has no spread: say so rather than print ± 0
        return f"{a[0]:.1%} (1 seed)" if pct else f"{_num(a[0])} (1 seed)"
    if pct:
        return f"{a.mean():.1%} ± {a.std():.1%}"
    return f"{_num(a.mean())} ± {_num(a.std())}"


def _num(x: float) -> str:
    """Whole numbers from 100 up, three significant digits below."""
    return f"{x:,.0f}" if abs(x) >= 100 else f"{x:.3g}"


def _seed_values(data: dict, case: str, policy: str, what: str = "measure") -> list[float]:
    c = data["cases"].get(case)
    row = c["rows"].get(policy) if c else None
    return [] if row is None else [v for v in row[what] if v is not None]


def table_ii(data: dict) -> list[list[str]]:
    """Rows of Table II: measure, then per case ours (mean ± std over seeds) and the paper's."""
    rows = []
    mid = data["settings"]["snapshot_days"][1]
    for key, label in TABLE_ROWS:
        label = f"After {_plural(mid)} (Q after day {mid})" if key == "day36" else label
        row = [label]
        for case in ("load", "ramp", "pv"):
            pct = case == "pv"
            row.append(_spread(_seed_values(data, case, table_policy(key, mid)), pct))
            paper = data["paper_table_ii"][case].get(key)
            row.append("—" if paper is None else (f"{paper:.1%}" if pct else f"{paper:,.0f}"))
        rows.append(row)
    return rows


def table_iii(data: dict) -> list[list[str]] | None:
    """Rows of Table III (case 0): the paper's FQI ours / paper, DQN ours / paper."""
    if not _seed_values(data, "load", "dqn"):
        return None
    mid = data["settings"]["snapshot_days"][1]
    final = data["cases"]["load"]["train_days"]
    labels = {"oracle": "Benchmark optimizer", "initial": "Initial phase (after day 0)",
              "day36": f"After {_plural(mid)}", "final": f"After {_plural(final)}"}
    dqn = {"oracle": "oracle", "initial": "dqn_day0", "day36": f"dqn_day{mid}", "final": "dqn"}
    rows = []
    for key, label in labels.items():
        paper = data["paper_table_iii"]
        rows.append([label, _spread(_seed_values(data, "load", table_policy(key, mid)), False),
                     f"{paper['fqi'][key]:,.0f}", _spread(_seed_values(data, "load", dqn[key]), False),
                     f"{paper['dqn'][key]:,.0f}"])
    return rows


def table_controllers(data: dict, case: str) -> list[list[str]]:
    """Every controller on the same held-out days: measure, × on/off bound's error (tracking) or share of the oracle
    (PV), paired Δ greedy, forced EV-steps per day and deadline misses; mean (± std) over seeds."""
    pct = case == "pv"
    rows = []
    for name, label in CONTROLLERS:
        if not _seed_values(data, case, name):
            continue
        ratio = _seed_values(data, case, name, "share_of_oracle" if pct else "on_off_multiple")
        ratio_s = "—" if not ratio else (f"{np.mean(ratio):.1%}" if pct else f"{np.mean(ratio):.2f}×")
        delta = _seed_values(data, case, name, "vs_greedy")
        delta_s = "—" if not delta or name == "greedy" else (
            f"{100 * np.mean(delta):+.2f}" if pct else f"{np.mean(delta):+,.0f}")
        forced = _seed_values(data, case, name, "forced_per_day")
        misses = _seed_values(data, case, name, "misses")
        rows.append([label, _spread(_seed_values(data, case, name), pct), ratio_s, delta_s,
                     "—" if not forced else f"{np.mean(forced):,.0f}", "—" if not misses else f"{int(sum(misses))}"])
    return rows


def table_paired(data: dict, case: str) -> list[list[str]]:
    """Per seed: FQI − greedy, MPC − greedy, FQI − MPC and the paper's FQI − greedy (mean per held-out day)."""
    c = data["cases"].get(case)
    if c is None:
        return []
    pct = case == "pv"
    seeds = c["seeds"]

    def cell(v: float | None) -> str:
        return "—" if v is None else (f"{100 * v:+.2f}" if pct else f"{v:+,.0f}")

    def per(name: str) -> list[float | None]:
        row = c["rows"].get(name)
        return row["measure"] if row else [None] * len(seeds)

    greedy, fqi, mpc, paper = per("greedy"), per("fqi"), per("mpc"), per("fqi_paper")

    def diff(a: list[float | None], b: list[float | None], i: int) -> float | None:
        return None if a[i] is None or b[i] is None else a[i] - b[i]  # type: ignore[operator]

    return [[str(s), cell(diff(fqi, greedy, i)), cell(diff(mpc, greedy, i)), cell(diff(fqi, mpc, i)),
             cell(diff(paper, greedy, i))] for i, s in enumerate(seeds)]


def on_off_summary(data: dict, case: str) -> list[str]:
    """Under a case's table: how well the on/off bound is proved over the seeds and what its replay loses."""
    bounds = [b for b in data["cases"][case].get("on_off_bound") or [] if b is not None]
    if not bounds:
        return []
    gaps = [b["mip_gap"] for b in bounds]
    gap = "unknown" if None in gaps else ("0 (the network LP's optimum is integral)" if max(gaps) == 0 else
                                          f"at most {max(gaps):.2%}")
    replays = [b["replay"] for b in bounds if b.get("replay")]
    line = (f"The on/off oracle is the on/off program's optimum over each seed's horizon, MIP gap {gap}; its row is "
            "the program's own figures (every EV on draws P for the step).")
    if replays:
        days = data["settings"]["eval_days"]
        share = np.mean([r["short_steps"] / r["steps"] for r in replays])
        kwh = np.mean([r["kwh_short"] / days for r in replays])
        lost = np.mean([(r["model_reward"] - r["replay_reward"]) / days for r in replays])
        unit = "kW·steps of PV used" if case == "pv" else "kW²"
        line += (f" Its schedule replayed with the simulator's physics is one more row: at {share:.0%} of the steps an "
                 f"EV's last step to full draws less than the full step the program counts ({kwh:,.1f} kWh a day), "
                 f"with no other EV put on to make it up; the replay loses {_num(lost)} {unit} a day to the program "
                 "(mean over the seeds), and policies that see the real draw can beat it.")
    return ["", line]


def _md_table(head: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head), *("| " + " | ".join(r) + " |" for r in rows)]


def format_tables(data: dict) -> str:
    s = data["settings"]
    seeds = len(s["seeds"])
    days = s["train_days"]
    lines = ["# Every controller on the same held-out days, and the paper's Tables II and III", "",
             f"{s['n_evs']} EVs; training days {days['load']} / {days['ramp']} / {days['pv']} (cases 0 / 1 / 2); "
             f"{_plural(seeds, 'seed')} ({', '.join(map(str, s['seeds']))}); every policy evaluated on the same "
             f"{_plural(s['eval_days'], 'held-out day')} ({data['eval_seed_rule']}; one warm-up day first) of each "
             "seed. "
             f"Cells: mean ± std over the seeds of the mean per held-out day of the reward (cases 0, 1: "
             f"−Σ (P_ref − P)² in kW²) or of PV utilisation (case 2). evfleet's learner: "
             f"{s['trees']} extra-trees, K = {s['iterations']}, Q = r̂ + C; the paper's: "
             f"{s['trees']} random-forest trees, K = {s['iterations']}, regrown from Q = 0 every day "
             "(`--exact-paper`)" + (f", trained on {_plural(len(s['paper_seeds']), 'seed')} "
                                    f"({', '.join(map(str, s['paper_seeds']))}) only" if s.get("paper_seeds") else "")
             + "." + (" **Quick run (CI sizes): not comparable with the paper.**"
                                      if s.get("quick") else ""), ""]
    head = ["controller", "reward / day", "× on/off bound's error", "Δ greedy / day", "forced EV-steps / day",
            "misses"]
    head_pv = ["controller", "PV utilisation", "share of oracle", "Δ greedy (points)", "forced EV-steps / day",
               "misses"]
    for letter, case, title in (("A", "load", "case 0, load following"), ("B", "ramp", "case 1, ramp service"),
                                ("C", "pv", "case 2, PV")):
        if case not in data["cases"]:
            continue
        lines += [f"## Table {letter}: every controller, {title}", ""]
        lines += _md_table(head_pv if case == "pv" else head, table_controllers(data, case))
        lines += on_off_summary(data, case)
        unit = "PV utilisation, points" if case == "pv" else "kW² per day"
        lines += ["", f"Paired per training seed ({unit}; > 0: the first is better):", ""]
        lines += _md_table(["seed", "FQI − greedy", "MPC − greedy", "FQI − MPC", "FQI (paper) − greedy"],
                           table_paired(data, case))
        lines.append("")
    lines += ["## Table II: performance of the learned behaviour (the paper's learner)", ""]
    head = ["", "Case 0 reward (ours)", "Case 0 (paper)", "Case 1 reward (ours)", "Case 1 (paper)",
            "Case 2 PV util. (ours)", "Case 2 (paper)"]
    lines += _md_table(head, table_ii(data))
    lines += ["", "## Table III: fitted Q-iteration against DQN (case 0, the paper's learner)", ""]
    t3 = table_iii(data)
    if t3 is None:
        lines.append("DQN not run (the `drl` extra is not installed, or it was switched off).")
    else:
        lines += _md_table(["", "FQI (ours)", "FQI (paper)", "DQN (ours)", "DQN (paper)"], t3)
    lines += ["", "The paper's rewards come from its own reference curves and fleet; only the ordering and the "
              "ratios between rows are comparable, not the absolute numbers.", "",
              f"Wall time: {data['timings_s']['total']:.0f} s."]
    return "\n".join(lines) + "\n"


def write_tables(data: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "tables.json", out / "tables.md", out / "training_curves.png"]
    paths[0].write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    paths[1].write_text(format_tables(data), encoding="utf-8")
    plot_training_curves(data, paths[2])
    return paths
