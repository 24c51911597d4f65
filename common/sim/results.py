"""What a run leaves behind: `summary.json`, `trace.csv` and a plot of the last day.

Files are deterministic for a given configuration, seed and policy (no wall-clock stamps), so
that two runs can be compared byte for byte.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from common.model.config import Case, Config
from common.sim.records import LIMIT_COLUMN, TRACE_COLUMNS, DaySummary, SimResult

_FLOAT_COLUMNS = {"fleet_kw", "signal_kw", "reward"}


def signal_name(case: Case) -> str:
    return "pv_kw" if case is Case.pv else "reference_kw"


def summary_dict(result: SimResult, config: Config) -> dict:
    days = [d.as_dict() for d in result.days]
    total = {
        "reward": float(sum(d.reward for d in result.days)),
        "energy_kwh": float(sum(d.energy_kwh for d in result.days)),
        "forced": int(sum(d.forced for d in result.days)),
        "deadline_misses": int(sum(d.deadline_misses for d in result.days)),
        "departures": int(sum(d.departures for d in result.days)),
    }
    if any(d.capped is not None for d in result.days):  # a site with a power limit (site.max_kw)
        total["capped"] = int(sum(d.capped or 0 for d in result.days))
    if result.case is Case.pv:
        pv = sum(d.pv_kwh or 0.0 for d in result.days)
        used = sum(d.pv_used_kwh or 0.0 for d in result.days)
        total |= {"pv_kwh": pv, "pv_used_kwh": used, "pv_utilisation": used / pv if pv > 0 else None}
    return {
        "case": result.case.value,
        "policy": result.policy,
        "seed": config.seed,
        "n_evs": config.fleet.n_evs,
        "days": len(result.days),
        "config_digest": config.digest(),
        "expected_daily_kwh": result.expected_daily_kwh,
        "total": total,
        "per_day": days,
        "config": config.model_dump(mode="json"),
    }


def write_summary(result: SimResult, config: Config, path: Path) -> dict:
    data = summary_dict(result, config)
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return data


def read_summary(path: Path) -> SimResult:
    """A run's case, policy and day summaries back from its `summary.json` (no trace)."""
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    days = [DaySummary(**d) for d in data["per_day"]]
    return SimResult(Case(data["case"]), data["policy"], days, {}, data["expected_daily_kwh"])


def write_trace(result: SimResult, path: Path) -> None:
    """One row per simulation step; the signal column is named for the case."""
    names = (*TRACE_COLUMNS, LIMIT_COLUMN) if LIMIT_COLUMN in result.trace else TRACE_COLUMNS
    header = [signal_name(result.case) if c == "signal_kw" else c for c in names]
    cols = [result.trace[c] for c in names]
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in zip(*cols, strict=True):
            w.writerow([f"{v:.6g}" if c in _FLOAT_COLUMNS else int(v) for c, v in zip(names, row, strict=True)])


def plot_last_day(result: SimResult, path: Path) -> None:
    """Fleet power against the reference or PV over the last simulated day."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result.trace
    last = t["day"] == t["day"].max()
    hours = t["minute"][last] / 60.0
    fig, ax = plt.subplots(figsize=(9, 4), dpi=110)
    label = "PV generation" if result.case is Case.pv else "reference"
    ax.step(hours, t["signal_kw"][last], where="post", label=label, color="tab:orange", lw=2)
    ax.step(hours, t["fleet_kw"][last], where="post", label=f"fleet ({result.policy})", color="tab:blue", lw=1.5)
    ax.set_xlabel("hour of day")
    ax.set_ylabel("kW")
    ax.set_xlim(0, 24)
    ax.set_xticks(np.arange(0, 25, 3))
    day = int(t["day"].max())
    ax.set_title(f"{result.case.value} case, day {day}: fleet power under {result.policy}")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
