"""The yardsticks on a sessions replay (docs/design.md §9.6): the oracle's horizon, its real-driver figures, the
table and the week's plot of `evfleet evaluate`.

**The oracle knows the real departures.** Its horizon (`sessions_horizon`) has one EV per session, plugged
from its arrival to its *real* departure, with room for what it requested. A driver who stays until the
declared departure (or longer) must leave with the whole request — a target it cannot reach is lowered
to the reach, the miss reported, as for the commute —, which every policy also guarantees (the critical
EVs are inside every action) by the declared departure, earlier. A driver who leaves before the declared
departure has no target: no policy, seeing only the declared time, guarantees one, so a target there
would make the oracle's program stricter than the policies' and its objective no bound. Knowing when
each driver really leaves, it may still serve them before they go: its row is labelled
`oracle (real departures)`. Each session is its own EV: the chain of a battery across stays (the
commute's trips) does not exist for different cars.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.model.config import Case, Config
from common.model.sessions import SessionFleet, build_replay, drivers_summary, outcomes
from common.sim.simulator import simulated_reference
from common.yardstick.oracle import Horizon, OracleSolution, build_horizon

ORACLE_LABEL = "oracle (real departures)"


def sessions_horizon(config: Config, case: Case, days: int, early_targets: bool = False) -> Horizon:
    """The replay's truth over `days` local days from the epoch, one oracle EV per session that arrives in it.

    A driver who leaves before the declared departure has no target (no policy can promise one); with
    `early_targets` he has his request at his real departure, lowered to what his station gives over the stay:
    each early leaver gets what charging at once would give him, and the oracle's error is the least a
    controller that serves early leavers as well as charging at once could have."""
    case = Case(case)
    r = build_replay(config)
    step = config.time.sim_step_min
    cal = config.time.calendar()
    n_steps = cal.day_start_step(days)  # local days: 23 or 25 hours across a daylight-saving switch
    sel = np.flatnonzero(r.arrive_min < n_steps * step)
    req = r.request_kwh[sel]
    capacity = float(req.max()) if sel.size else 1.0
    start = r.arrive_min[sel] // step
    end = np.minimum(r.depart_min[sel] // step, n_steps)
    if case is Case.pv:
        from common.model.pv import make_pv_source

        source = make_pv_source(config)
        signal = np.concatenate([cal.fit_day(source.day(d).kw, d) for d in range(days)])  # as the simulator does
    else:
        signal = simulated_reference(config, case, 0, days)[2][:n_steps]
    return Horizon(
        config=config, case=case, days=days, n_evs=int(sel.size), n_steps=n_steps, step_min=step, dt_h=step / 60.0,
        capacity_kwh=capacity, power_kw=config.fleet.charge_power_kw, signal_kw=np.asarray(signal, dtype=np.float64),
        initial_kwh=capacity - req, stay_ev=np.arange(sel.size), stay_start=start.astype(np.int64),
        stay_end=end.astype(np.int64), stay_deadline=r.depart_min[sel] // step < n_steps,
        stay_target_kwh=np.where((r.depart_min[sel] < r.declared_min[sel]) & (not early_targets), capacity - req,
                                 capacity),
        stay_trip_kwh=np.zeros(sel.size),
        stay_first=np.ones(sel.size, dtype=bool), ev_max_kw=r.max_kw[r.slot[sel]].copy(),
        ev_modulating=np.zeros(sel.size, dtype=bool),
    )


def horizon_for(config: Config, case: Case, days: int, early_targets: bool = False) -> Horizon:
    """The oracle's horizon of the configuration's fleet source (`early_targets`: `sessions_horizon`'s)."""
    if config.fleet.source == "sessions":
        return sessions_horizon(config, case, days, early_targets)
    return build_horizon(config, case, days)


def oracle_drivers(solution: OracleSolution, config: Config, from_day: int) -> dict:
    """The real-driver figures of an oracle schedule over its days from `from_day` on."""
    r = build_replay(config)
    cal, step = config.time.calendar(), config.time.sim_step_min
    sel = np.flatnonzero(r.arrive_min < cal.day_start_min(solution.days))
    delivered = np.zeros(r.n_sessions)
    delivered[sel] = np.asarray(solution.power_kw.sum(axis=1)).ravel() * step / 60.0
    o = outcomes(r, delivered, step, cal.day_start_min(from_day), cal.day_start_min(solution.days))
    return drivers_summary(r, o, step)


def fleet_drivers(fleet: SessionFleet, config: Config, from_day: int, to_day: int) -> dict:
    """The real-driver figures of a simulated run's sessions fleet over local days [from_day, to_day)."""
    r = fleet.replay
    cal, step = config.time.calendar(), config.time.sim_step_min
    o = outcomes(r, fleet.delivered_kwh, step, cal.day_start_min(from_day), cal.day_start_min(to_day))
    return drivers_summary(r, o, step)


def left_early_gap(rows: dict[str, dict]) -> dict[str, float]:
    """Per policy, the share of the left-early shortfall between greedy (declared departures) and charging at once
    (`uncontrolled`, the floor: nobody gives an early leaver more) that it closes: 0 is greedy's, 1 charging at
    once's (docs/design.md §9.7). Empty without both rows or without a gap."""
    if "greedy" not in rows or "uncontrolled" not in rows:
        return {}
    g, u = rows["greedy"]["left_early_kwh"], rows["uncontrolled"]["left_early_kwh"]
    if g - u <= 1e-9:
        return {}
    return {n: (g - b["left_early_kwh"]) / (g - u) for n, b in rows.items()}


def drivers_markdown(rows: dict[str, dict]) -> str:
    """The real-driver table of an evaluation (policy → block), markdown."""
    gap = left_early_gap(rows)
    head = ["policy", "sessions", "delivered / requested kWh", "served", "shortfall: left early kWh (n)",
            "gap closed", "controller kWh (n)", "unreachable kWh (n)", "overstays", "forced EV-steps / day"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for name, b in rows.items():
        share = "—" if b["delivered_share"] is None else f"{b['delivered_share']:.1%}"
        forced = b.get("forced_per_day")
        label = ORACLE_LABEL if name == "oracle" else name
        lines.append(f"| {label} | {b['sessions']} ({b['assumed']} assumed) | "
                     f"{b['delivered_kwh']:,.1f} / {b['requested_kwh']:,.1f} ({share}) | {b['served']} | "
                     f"{b['left_early_kwh']:,.1f} ({b['left_early']}) | "
                     f"{'—' if name not in gap else f'{gap[name]:.0%}'} | "
                     f"{b['controller_kwh']:,.1f} ({b['controller']}) | "
                     f"{b['unreachable_kwh']:,.1f} ({b['unreachable']}) | {b['overstays']} | "
                     f"{'—' if forced is None else f'{forced:,.1f}'} |")
    return "\n".join(lines) + "\n"


def plot_sessions_week(runs: dict, step_min: float, path: Path, names: tuple[str, ...] = (
        "oracle", "mpc", "greedy", "fqi")) -> None:
    """The reported days of an evaluation: fleet power of the main policies against the signal (top) and each
    policy's shortfall split (bottom)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13, 7), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, height_ratios=(2, 1))
    shown = [n for n in names if n in runs]
    first = runs[shown[0]] if shown else next(iter(runs.values()))
    h = np.arange(first.signal_kw.size) * step_min / 60.0
    ax1.step(h, first.signal_kw, where="post", color="0.3", lw=1.5, label="signal (reference or PV)")
    for i, n in enumerate(shown):
        ax1.step(h, runs[n].fleet_kw, where="post", color=f"C{i}", lw=1, label=ORACLE_LABEL if n == "oracle" else n)
    ax1.set(xlabel="hours from the first reported day", ylabel="kW", xlim=(0, h[-1] if h.size else 1))
    ax1.legend(loc="upper right", fontsize=8)
    blocks = {n: r.drivers for n, r in runs.items() if getattr(r, "drivers", None)}
    x = np.arange(len(blocks))
    bottom = np.zeros(len(blocks))
    for key, colour in (("left_early_kwh", "C1"), ("controller_kwh", "C3"), ("unreachable_kwh", "0.6")):
        v = np.array([b[key] for b in blocks.values()])
        ax2.bar(x, v, bottom=bottom, color=colour, label=key.removesuffix("_kwh").replace("_", " "))
        bottom += v
    ax2.set_xticks(x, [("oracle*" if n == "oracle" else n) for n in blocks], fontsize=8)
    ax2.set(ylabel="shortfall, kWh")
    ax2.legend(fontsize=8)
    ax2.set_title("shortfall against the requests (*: the oracle knows the real departures)", fontsize=9)
    fig.savefig(path, dpi=100)


def driver_calibration(config: Config, model: object, from_day: int, to_day: int) -> dict:
    """The driver model's calibration on the stays that arrived in local days [from_day, to_day) and left (it
    was fitted before them): pinball loss against the declared departures and requests, coverage per level."""
    from common.learn.drivers import calibration

    table = build_replay(config).history
    assert table is not None
    cal = config.time.calendar()
    rows = np.flatnonzero((table.arrive_min >= cal.day_start_min(from_day))
                          & (table.arrive_min < cal.day_start_min(to_day)))
    return calibration(model, table, cal, rows)  # type: ignore[arg-type]


def calibration_markdown(c: dict) -> str:
    """The driver model's calibration as markdown: per target, pinball loss against the declared rule, coverage."""
    names = {"stay_h": "real stay (h)", "energy_kwh": "energy really taken (kWh)"}
    lines = [f"Driver model: fitted on {c['fitted_on']} stays before the reported days, checked on the {c['stays']} "
             "stays that arrived in them. Pinball loss (lower is better) against the rule 'the declared departure "
             "(request) is the truth'; coverage: the share of stays at or below each predicted quantile (a "
             "calibrated level τ covers τ).", ""]
    targets = [t for t in names if t in c]
    head = ["quantile"] + [f"{names[t]}: pinball · declared · coverage" for t in targets]
    lines += ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for i, level in enumerate(c["levels"]):
        cells = [f"{level:.0%}"]
        for t in targets:
            p = c[t]["per_level"][i]
            cov = "—" if p["coverage"] is None else f"{p['coverage']:.0%}"
            cells.append(f"{p['pinball']:.3f} · {p['pinball_declared']:.3f} · {cov}")
        lines.append("| " + " | ".join(cells) + " |")
    skill = "; ".join(f"{names[t]}: mean pinball {c[t]['pinball']:.3f} against {c[t]['pinball_declared']:.3f} "
                      f"declared ({_skill(c[t]['skill'])}), coverage off by {_pct(c[t]['coverage_error'])} "
                      "on average" for t in targets)
    return "\n".join(lines) + "\n\n" + skill + ".\n"


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{x:.0%}"


def _skill(x: float | None) -> str:
    """A pinball skill (1 − model / declared) in words: a model worse than the declarations says so."""
    if x is None:
        return "—"
    return f"{x:.0%} better" if x >= 0 else f"{-x:.0%} worse"
