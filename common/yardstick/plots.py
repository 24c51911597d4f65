"""The figures of an evaluation and of a reproduction: the paper's Figs. 4–11 on our model."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from common.model.config import Case
from common.yardstick.run import WARMUP_DAYS, CaseEvaluation

SOC_EV = 51  # the paper's EV_51 (or the last EV of a smaller fleet)


def plot_evaluation(ev: CaseEvaluation, out: Path, prefix: str = "") -> list[Path]:
    """The paper's Figs. 5–10 on our model: one day's fleet power per policy, one EV's SOC over three
    days, and fleet power against PV (or the reference) over three days."""
    out = Path(out)
    if ev.drivers():  # a sessions replay: no battery to plot, the week and its shortfall instead (§9.6)
        from common.yardstick.sessions import plot_sessions_week

        paths = [out / f"{prefix}power_day.png", out / f"{prefix}three_days.png", out / f"{prefix}sessions_week.png"]
        plot_power_day(ev, paths[0])
        plot_three_days(ev, paths[1], days=min(3, ev.days))
        plot_sessions_week(ev.runs, 1440.0 * ev.days / ev.runs["oracle"].fleet_kw.size, paths[2])
        return paths
    paths = [out / f"{prefix}power_day.png", out / f"{prefix}soc_ev.png", out / f"{prefix}three_days.png"]
    plot_power_day(ev, paths[0])
    plot_soc(ev, paths[1])
    plot_three_days(ev, paths[2])
    return paths


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_power_day(ev: CaseEvaluation, path: Path, day: int = 0) -> None:
    """Fleet power, forced power and P·n_max against the signal on reported day `day`, one panel per policy."""
    plt = _plt()
    names = list(ev.runs)
    spd = ev.runs["oracle"].fleet_kw.size // ev.days
    sl = slice(day * spd, (day + 1) * spd)
    cols = 2
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(12, 2.6 * rows), dpi=100, sharex=True, sharey=True, squeeze=False)
    hours = np.arange(spd) * 24.0 / spd
    label = "PV" if ev.case is Case.pv else "reference"
    for ax, name in zip(axes.flat, names, strict=False):
        r = ev.runs[name]
        ax.step(hours, r.signal_kw[sl], where="post", color="tab:orange", lw=2, label=label)
        ax.bar(hours, r.fleet_kw[sl], width=24.0 / spd, align="edge", color="tab:blue", alpha=0.6, label="fleet")
        if r.forced_kw is not None:
            ax.step(hours, r.forced_kw[sl], where="post", color="black", lw=1, label="forced")
        if r.n_max_kw is not None:
            ax.step(hours, r.n_max_kw[sl], where="post", color="tab:green", lw=0.8, ls=":", label="P·n_max")
        ax.set_title(f"{name}: reward {r.reward[day]:,.0f}", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(names):]:
        ax.set_visible(False)
    top = max(float(max(r.signal_kw[sl].max(), r.fleet_kw[sl].max())) for r in ev.runs.values())
    axes.flat[0].set_ylim(0, 1.15 * top if top > 0 else 1.0)  # P·n_max may run off the top: the power matters
    legend_at = next((k for k, n in enumerate(names) if ev.runs[n].simulated), 0)
    axes.flat[legend_at].legend(fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("hour of day")
        ax.set_xticks(np.arange(0, 25, 3))
    fig.suptitle(f"{ev.case.value} case, held-out day {WARMUP_DAYS + day} (seed {ev.seed}): fleet power, kW")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_soc(ev: CaseEvaluation, path: Path, ev_id: int | None = None, days: int = 3,
             names: tuple[str, ...] = ("oracle_on_off_schedule", "fqi", "mpc", "greedy", "fqi_paper", "dqn")) -> None:
    """SOC of one EV over (up to) three reported days under the policies `names` that ran (the paper's
    Figs. 7 and 10)."""
    plt = _plt()
    runs = {n: ev.runs[n] for n in names if n in ev.runs and ev.runs[n].soc is not None}
    if not runs:
        runs = {n: r for n, r in ev.runs.items() if r.soc is not None}
    i = min(SOC_EV, ev.n_evs - 1) if ev_id is None else ev_id
    fig, ax = plt.subplots(figsize=(10, 4), dpi=100)
    for name, r in runs.items():
        n = min(days * (r.soc.shape[0] // ev.days), r.soc.shape[0])
        hours = np.arange(n) * 24.0 * ev.days / r.soc.shape[0]
        ax.step(hours, 100 * r.soc[:n, i], where="post", label=name, lw=1.2)
    ax.set_xlabel(f"hour from the start of held-out day {WARMUP_DAYS}")
    ax.set_ylabel("SOC, %")
    ax.set_ylim(0, 102)
    ax.set_title(f"{ev.case.value} case: SOC of EV {i} over {min(days, ev.days)} held-out days")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=4, loc="lower left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_three_days(ev: CaseEvaluation, path: Path, days: int = 3,
                    names: tuple[str, ...] = ("oracle", "fqi", "mpc", "greedy")) -> None:
    """Fleet power against PV (or the reference) over three reported days (the paper's Fig. 8)."""
    plt = _plt()
    shown = [n for n in names if n in ev.runs] or list(ev.runs)[:1]
    spd = ev.runs["oracle"].fleet_kw.size // ev.days
    n = min(days, ev.days) * spd
    hours = np.arange(n) * 24.0 / spd
    fig, axes = plt.subplots(len(shown), 1, figsize=(11, 2.4 * len(shown)), dpi=100, sharex=True, squeeze=False)
    label = "PV" if ev.case is Case.pv else "reference"
    for ax, name in zip(axes[:, 0], shown, strict=True):
        r = ev.runs[name]
        ax.fill_between(hours, r.signal_kw[:n], step="post", color="tab:orange", alpha=0.35, label=label)
        ax.step(hours, r.fleet_kw[:n], where="post", color="tab:blue", lw=1, label="fleet")
        if r.forced_kw is not None:
            ax.step(hours, r.forced_kw[:n], where="post", color="black", lw=0.8, label="forced")
        util = ""
        if r.pv_utilisation is not None:
            util = f", PV utilisation {np.nanmean(r.pv_utilisation[: min(days, ev.days)]):.1%}"
        ax.set_title(f"{name}{util}", fontsize=9)
        ax.set_ylabel("kW")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel(f"hour from the start of held-out day {WARMUP_DAYS}")
    fig.suptitle(f"{ev.case.value} case: {'PV use' if ev.case is Case.pv else 'tracking'} over "
                 f"{min(days, ev.days)} held-out days")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_training_curves(data: dict, path: Path) -> None:
    """Reward per training day of every learner per seed (evfleet's FQI, the paper's, the DQN): Figs. 4 and 11."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4), dpi=100)
    for ax, case in zip(axes, ("load", "ramp", "pv"), strict=True):
        c = data["cases"].get(case)
        if c is None:
            continue
        for name, curve in c["training_curves"].items():
            color = "tab:red" if name.startswith("dqn") else "tab:green" if name.startswith("fqi_paper") else "tab:blue"
            ax.plot(curve, lw=1, color=color, alpha=0.8, label=name)
        ax.set_title(f"case {case}: reward per training day")
        ax.set_xlabel("day")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        if case != "pv":
            ax.set_yscale("symlog")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
