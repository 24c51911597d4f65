"""Evaluations and reproductions as Markdown and JSON: `results.md`, `tables.md` and their JSON twins."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from common.model.config import Case
from common.yardstick.plots import plot_evaluation, plot_training_curves
from common.yardstick.run import WARMUP_DAYS, CaseEvaluation

TABLE_ROWS: tuple[tuple[str, str], ...] = (
    ("oracle", "Benchmark optimizer (continuous oracle)"), ("initial", "Initial phase (Q after day 0)"),
    ("day36", "After 36 days (Q after day 36)"), ("final", "Final performance (Q after the last day)"),
    ("greedy", "Myopic greedy (ours only)"),
)


def _plural(n: int, what: str = "day") -> str:
    """`1 day`, `2 days` (and `1 held-out day`, `7 held-out days`)."""
    return f"{n} {what}" if n == 1 else f"{n} {what}s"


def _fmt(x: float | None, spec: str = ",.1f") -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def format_markdown(ev: CaseEvaluation) -> str:
    pv = ev.case is Case.pv
    unit = "kW·steps (Σ min(PV, P))" if pv else "kW² (−Σ (P_ref − P)²)"
    held_out, warmup = _plural(ev.days, "held-out day"), _plural(WARMUP_DAYS, "warm-up day")
    lines = [f"### Case {ev.case.value}: {held_out} (after {warmup}), seed {ev.seed}, {ev.n_evs} EVs", "",
             f"Reward per day in {unit}, mean ± std over the days. Share of the oracle: "
             + ("PV used as a share of the continuous oracle's." if pv
                else "squared tracking error as a multiple of the continuous oracle's (lower is better)."), ""]
    head = ["policy", "reward / day", "PV utilisation" if pv else None, "forced EV-steps / day", "deadline misses",
            "share of oracle" if pv else "× oracle error"]
    head = [h for h in head if h is not None]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in ev.rows:
        cells = [r.name, f"{_fmt(r.reward_mean)} ± {_fmt(r.reward_std)}"]
        if pv:
            cells.append(f"{_fmt(r.pv_utilisation_mean, '.1%')} ± {_fmt(r.pv_utilisation_std, '.1%')}")
        cells += [_fmt(r.forced_per_day), str(r.deadline_misses)]
        if pv:
            cells.append(_fmt(r.share_of_oracle, ".1%"))
        elif r.share_of_oracle is not None:
            cells.append(_fmt(r.share_of_oracle, ",.1f") + "×")
        else:
            cells.append("— (oracle error ≈ 0)" if r.name != "oracle" else "1×")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    if ev.oracle_on_off_gap is not None:
        lines.append(f"On/off oracle: its model objective is {_fmt(ev.oracle_on_off_gap, ',.1f')} below the "
                     f"continuous bound over the {WARMUP_DAYS + ev.days}-day horizon; oracle solve time "
                     f"{ev.oracle_seconds:.1f} s.")
    lines.append("Bound check (whole horizon, warm-up included): "
                 + ("OK, no policy above the continuous oracle." if not ev.bound_violations
                    else f"VIOLATED by {', '.join(ev.bound_violations)}."))
    lines += [f"Note: {n}" for n in ev.notes]
    return "\n".join(lines) + "\n"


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


def _spread(values: list[float], pct: bool) -> str:
    if not values:
        return "—"
    a = np.asarray(values, dtype=float)
    if pct:
        return f"{a.mean():.1%} ± {a.std():.1%}"
    return f"{_num(a.mean())} ± {_num(a.std())}"


def _num(x: float) -> str:
    """Whole numbers from 100 up, three significant digits below."""
    return f"{x:,.0f}" if abs(x) >= 100 else f"{x:.3g}"


def table_ii(data: dict) -> list[list[str]]:
    """Rows of Table II: measure, then per case ours (mean ± std over seeds) and the paper's."""
    rows = []
    mid = data["settings"]["snapshot_days"][1]
    for key, label in TABLE_ROWS:
        label = f"After {_plural(mid)} (Q after day {mid})" if key == "day36" else label
        row = [label]
        for case in ("load", "ramp", "pv"):
            c = data["cases"].get(case)
            pct = case == "pv"
            row.append(_spread(c["per_seed"][key], pct) if c else "—")
            paper = data["paper_table_ii"][case].get(key)
            row.append("—" if paper is None else (f"{paper:.1%}" if pct else f"{paper:,.0f}"))
        rows.append(row)
    return rows


def table_iii(data: dict) -> list[list[str]] | None:
    """Rows of Table III (case 0): FQI ours / paper, DQN ours / paper."""
    c = data["cases"].get("load")
    if c is None or not c.get("dqn_per_seed"):
        return None
    mid = data["settings"]["snapshot_days"][1]
    final = c["train_days"]
    labels = {"oracle": "Benchmark optimizer", "initial": "Initial phase (after day 0)",
              "day36": f"After {_plural(mid)}", "final": f"After {_plural(final)}"}
    rows = []
    for key, label in labels.items():
        dq = c["per_seed"]["oracle"] if key == "oracle" else c["dqn_per_seed"][key]
        rows.append([label, _spread(c["per_seed"][key], False), f"{data['paper_table_iii']['fqi'][key]:,.0f}",
                     _spread(dq, False), f"{data['paper_table_iii']['dqn'][key]:,.0f}"])
    return rows


def _md_table(head: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head), *("| " + " | ".join(r) + " |" for r in rows)]


def format_tables(data: dict) -> str:
    s = data["settings"]
    seeds = len(s["seeds"])
    days = s["train_days"]
    lines = ["# Reproduction of the paper's Tables II and III", "",
             f"{s['n_evs']} EVs; training days {days['load']} / {days['ramp']} / {days['pv']} (cases 0 / 1 / 2); "
             f"{_plural(seeds, 'seed')} ({', '.join(map(str, s['seeds']))}); each Q-function evaluated greedily on "
             f"{_plural(s['eval_days'], 'held-out day')} ({data['eval_seed_rule']}; one warm-up day first). "
             f"Ours: mean ± std over the seeds of the mean reward per held-out day (cases 0, 1: "
             f"−Σ (P_ref − P)² in kW²) or of PV utilisation (case 2). FQI: extra-trees, {s['trees']} trees, "
             f"K = {s['iterations']}." + (" **Quick run (CI sizes): not comparable with the paper.**"
                                           if s.get("quick") else ""), "",
             "## Table II: performance of the learned behaviour", ""]
    head = ["", "Case 0 reward (ours)", "Case 0 (paper)", "Case 1 reward (ours)", "Case 1 (paper)",
            "Case 2 PV util. (ours)", "Case 2 (paper)"]
    lines += _md_table(head, table_ii(data))
    lines += ["", "## Table III: fitted Q-iteration against DQN (case 0)", ""]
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
