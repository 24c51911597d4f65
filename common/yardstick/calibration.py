"""Calibration of the commute model: what the fleet actually does, measured, not assumed.

Why this module exists: the README and the closing note must state how much energy the fleet
needs, when it is plugged in and where, how deep a day's SOC swing is, how its workplace hours
compare with real drivers (the Caltech ACN sessions bundled in `common/model/data`), and how big the
PV plant is against what the fleet can absorb. Those figures come from running the very fleet
model the learner trains on (`FleetSim` under a baseline policy), so a change of `CommuteConfig`
shows up here instead of silently invalidating a number in the prose.

Day 0 starts from a special state (`initial_soc`: every EV home and short of a night's charge),
so only days 1..days-1 are measured. Everything is deterministic: the fleet, the days and the PV
come from the config's named random streams, and the report holds no timings.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from common.control.registry import make_policy
from common.model.bundled import CALTECH_SESSIONS
from common.model.config import MINUTES_PER_DAY, Config, ConfigError, parse_config
from common.model.fleet import HOME, TO_WORK, WORK, Departures, Fleet
from common.model.pv import clear_sky_kw, make_pv_source
from common.model.sessions import read_sessions
from common.sim.simulator import FleetSim

CALTECH_CSV = CALTECH_SESSIONS
CALTECH_TZ = "America/Los_Angeles"

_COMMUTER_MIN_STAY_H = 4.0  # a Caltech session counts as a commute: arrived before noon, stayed this long
_DIGITS = 4  # floats in the report are rounded so the JSON reads well and compares exactly


class _RecordingFleet(Fleet):
    """The fleet model, unchanged, plus a log of what it did (per simulation step and per stay).

    It observes through the two public calls `FleetSim` makes — `advance_events` (once per
    instant) and `charge` (once per simulation step) — and never alters their results.
    """

    def __init__(self, config: Config, days: int) -> None:
        self._days = days
        super().__init__(config)

    def reset(self) -> None:
        super().reset()
        n, days, steps = self.n, self._days, self.config.time.steps_per_day
        self.n_home = np.zeros((days, steps), dtype=np.int64)
        self.n_work = np.zeros((days, steps), dtype=np.int64)
        self.work_arrival_min = np.full((days, n), np.nan)  # minute of the day
        self.work_departure_min = np.full((days, n), np.nan)
        self.work_room_kwh = np.zeros((days, n))  # (1 − SOC)·battery when plugging in at work
        self.driven_kwh = np.zeros((days, n))  # SOC lost on the road, in kWh

    def advance_events(self) -> tuple[Departures, np.ndarray]:
        before_loc, before_soc = self.location.copy(), self.soc.copy()
        result = super().advance_events()
        day, minute = divmod(self.now, MINUTES_PER_DAY)
        if day < self._days:
            arrived = (before_loc == TO_WORK) & (self.location == WORK)
            left = (before_loc == WORK) & (self.location != WORK)
            self.work_arrival_min[day, arrived] = minute
            self.work_departure_min[day, left] = minute
            self.work_room_kwh[day, arrived] = (1.0 - self.soc[arrived]) * self.capacity
            self.driven_kwh[day] += (before_soc - self.soc) * self.capacity
        return result

    def charge(self, on: np.ndarray) -> float:
        day, minute = divmod(self.now, MINUTES_PER_DAY)
        if day < self._days:
            k = minute // self.config.time.sim_step_min
            self.n_home[day, k] = np.count_nonzero(self.location == HOME)
            self.n_work[day, k] = np.count_nonzero(self.location == WORK)
        return super().charge(on)


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return {"mean": float(x.mean()), "std": float(x.std()), "p50": float(np.median(x))}


def _by_hour(counts: np.ndarray, hour_of_step: np.ndarray) -> np.ndarray:
    """Mean over days and over the steps of each clock hour of a (days, steps) array."""
    per_step = counts.mean(axis=0)
    return np.bincount(hour_of_step, per_step, minlength=24) / np.bincount(hour_of_step, minlength=24)


def _hour_histogram(hours: np.ndarray) -> list[float]:
    """Share of events falling in each clock hour 0..23."""
    counts = np.bincount(np.floor(np.asarray(hours)).astype(np.int64) % 24, minlength=24)
    return (counts / max(1, counts.sum())).tolist()


def _rounded(obj: object) -> object:
    if isinstance(obj, float):
        return round(obj, _DIGITS)
    if isinstance(obj, dict):
        return {k: _rounded(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_rounded(v) for v in obj]
    return obj


def caltech_sessions(path: Path | None = None) -> pd.DataFrame:
    """Real workplace sessions (default: the bundled Caltech ACN file, Feb–May 2020), times in local hours.

    Read by `common.model.sessions.read_sessions` (either ACN format; rows it cannot use are skipped), in
    order of arrival. Times in the file carry their UTC offset (PST −08:00, PDT −07:00); they are read as
    instants and converted to America/Los_Angeles, so an hour is the driver's wall-clock hour on both sides
    of the DST change. Adds `arrival_h`, `departure_h`, `estimated_departure_h` (clock hours in [0, 24)),
    `duration_h`, `gap_h` (departure − declared departure, hours: > 0 means the driver stayed longer than
    declared; NaN without a user input, `claimed` false) and `weekday`.
    """
    f = read_sessions(path if path is not None else CALTECH_CSV)
    recs = sorted(f.records, key=lambda r: r.arrival)
    nat = pd.NaT
    df = pd.DataFrame({
        "arrival": [r.arrival for r in recs], "departure": [r.departure for r in recs],
        "estimated_departure": [r.declared_departure if r.declared_departure is not None else nat for r in recs],
        "requested_kwh": [np.nan if r.requested_kwh is None else r.requested_kwh for r in recs],
        "delivered_kwh": [r.delivered_kwh for r in recs], "station_id": [r.station_id for r in recs],
        "session_id": [r.session_id for r in recs],
        "claimed": [r.declared_departure is not None for r in recs],
    })
    for col in ("arrival", "departure", "estimated_departure"):
        df[col] = pd.to_datetime(df[col], utc=True).dt.tz_convert(CALTECH_TZ)
        t = df[col].dt
        df[f"{col}_h"] = t.hour + t.minute / 60 + t.second / 3600
    df["duration_h"] = (df["departure"] - df["arrival"]).dt.total_seconds() / 3600
    df["gap_h"] = (df["departure"] - df["estimated_departure"]).dt.total_seconds() / 3600
    df["weekday"] = df["arrival"].dt.day_of_week < 5
    return df


def _hours(df: pd.DataFrame) -> dict:
    return {k: _stats(df[k].to_numpy()) for k in ("arrival_h", "departure_h", "duration_h")}


def _caltech_report(path: Path | None) -> dict:
    """Weekday figures of the real sessions, all of them and the commuter-like part.

    The garage also serves midday visitors and short top-ups, which the commute model does not
    represent; "commuters" (arrived before noon, stayed at least `_COMMUTER_MIN_STAY_H`) is the
    part it does, so both comparisons are reported.
    """
    df = caltech_sessions(path)
    wk = df[df["weekday"]]
    commuters = wk[(wk["arrival_h"] < 12) & (wk["duration_h"] >= _COMMUTER_MIN_STAY_H)]
    gap = wk.loc[wk["claimed"], "gap_h"].to_numpy()
    return {
        "sessions": len(df),
        "weekday_sessions": len(wk),
        **_hours(wk),
        "commuter_sessions": len(commuters),
        "commuters": _hours(commuters),
        "claimed_sessions": len(gap),
        "departure_gap_h": {
            **_stats(gap),
            "p10": float(np.percentile(gap, 10)),
            "p90": float(np.percentile(gap, 90)),
            "share_left_early": float((gap < 0).mean()),
            "share_left_1h_early": float((gap < -1).mean()),
        },
        "arrival_hist": _hour_histogram(wk["arrival_h"].to_numpy()),
        "departure_hist": _hour_histogram(wk["departure_h"].to_numpy()),
    }


def calibrate(config: Config, days: int = 14, policy: str = "uncontrolled",
              caltech_path: Path | None = None, on_day: Callable[[int], None] | None = None) -> dict:
    """Run the fleet model for `days` days under `policy` and measure it against its claims.

    Returns a JSON-ready dict (see `format_calibration` for the figures it holds). Uncontrolled
    charging is the default because it always charges: in steady state the energy charged per
    day is the energy driven, which is what `EVParams.expected_daily_kwh` claims. `on_day(n)` is
    called after each simulated day with the number of days done (a progress bar).
    """
    if days < 2:
        raise ValueError("days must be at least 2 (day 0 is not measured)")
    rec = _RecordingFleet(config, days)
    sim = FleetSim(config, fleet=rec)
    pol = make_policy(policy)
    pol.reset(config, sim.case)
    decision = sim.reset()
    for day in range(days):
        for _ in range(config.time.controls_per_day):
            decision, _, _ = sim.step(pol.act(decision))
        if on_day is not None:
            on_day(day + 1)

    dt_h = config.time.sim_step_min / 60.0
    n, battery = config.fleet.n_evs, config.fleet.battery_kwh
    measured = slice(1, days)
    energy = np.array([d.energy_kwh for d in sim.days[measured]])
    expected = rec.params.expected_daily_kwh

    hour_of_step = np.arange(config.time.steps_per_day) * config.time.sim_step_min // 60
    home = _by_hour(rec.n_home[measured], hour_of_step) / n
    work = _by_hour(rec.n_work[measured], hour_of_step) / n

    drop = (rec.driven_kwh[measured] / battery).ravel()
    arr_h = rec.work_arrival_min[measured].ravel() / 60
    dep_h = rec.work_departure_min[measured].ravel() / 60
    stay_h = dep_h - arr_h
    model_work = {
        "arrival_h": _stats(arr_h),
        "departure_h": _stats(dep_h),
        "duration_h": _stats(stay_h),
        "arrival_hist": _hour_histogram(arr_h[np.isfinite(arr_h)]),
        "departure_hist": _hour_histogram(dep_h[np.isfinite(dep_h)]),
    }
    real = _caltech_report(caltech_path)
    keys, stats = ("arrival_h", "departure_h", "duration_h"), ("mean", "std", "p50")
    diff = {k: {s: model_work[k][s] - real[k][s] for s in stats} for k in keys}
    diff_commuters = {k: {s: model_work[k][s] - real["commuters"][k][s] for s in stats} for k in keys}

    pv_clear = float(clear_sky_kw(config, 1).sum() * dt_h)
    source = make_pv_source(config)
    pv_days = np.array([source.day(d).kw.sum() * dt_h for d in range(1, days)])
    absorbable = rec.work_room_kwh[measured].sum(axis=1)

    report = {
        "config_digest": config.digest(),
        "n_evs": n,
        "days": days,
        "measured_days": days - 1,
        "policy": policy,
        "battery_kwh": battery,
        "energy": {
            "charged_kwh_per_day": _stats(energy),
            "driven_kwh_per_day": _stats(rec.driven_kwh[measured].sum(axis=1)),
            "expected_daily_kwh": expected,
            "charged_over_expected": float(energy.mean() / expected),
            "deadline_misses": int(sum(d.deadline_misses for d in sim.days[measured])),
        },
        "plugged_share_by_hour": {
            "all": (home + work).tolist(),
            "home": home.tolist(),
            "work": work.tolist(),
        },
        "soc_drop_per_day": {
            "mean": float(drop.mean()),
            "p10": float(np.percentile(drop, 10)),
            "p50": float(np.percentile(drop, 50)),
            "p90": float(np.percentile(drop, 90)),
        },
        "work": {"model": model_work, "caltech": real, "model_minus_caltech": diff,
                 "model_minus_caltech_commuters": diff_commuters},
        "pv": {
            "plant_kwp": config.pv.plant_size_kwp(n),
            "source": config.pv.source,
            "clear_day_kwh": pv_clear,
            "mean_day_kwh": float(pv_days.mean()),
            "clear_day_over_fleet_energy": pv_clear / float(energy.mean()),
            "absorbable_at_work_kwh_per_day": _stats(absorbable),
            "clear_day_over_absorbable_at_work": pv_clear / float(absorbable.mean()),
        },
    }
    return _rounded(report)


def plot_calibration(report: dict, path: Path) -> None:
    """One PNG: when the fleet is plugged (home/work) and its workplace hours against Caltech."""
    from matplotlib.figure import Figure  # a bare Figure renders with Agg; no pyplot state

    fig = Figure(figsize=(12, 4.5), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    hours = np.arange(24) + 0.5
    share = report["plugged_share_by_hour"]
    for key, style in (("all", "k-"), ("home", "C0--"), ("work", "C1--")):
        ax1.plot(hours, share[key], style, label=key)
    ax1.set(xlim=(0, 24), ylim=(0, 1.02), xticks=range(0, 25, 3), xlabel="hour of day",
            ylabel="share of EVs plugged", title=f"Model: EVs plugged ({report['policy']})")
    ax1.legend()
    work = report["work"]
    edges = np.arange(25)
    for key, colour in (("arrival_hist", "C2"), ("departure_hist", "C3")):
        what = key.removesuffix("_hist")
        ax2.bar(hours, work["caltech"][key], width=1.0, alpha=0.35, color=colour,
                label=f"Caltech {what}")
        ax2.stairs(work["model"][key], edges, color=colour, linewidth=2, label=f"model {what}")
    ax2.set(xlim=(0, 24), xticks=range(0, 25, 3), xlabel="hour of day", ylabel="share of stays",
            title=f"Workplace hours: model vs Caltech (weekdays, n={work['caltech']['weekday_sessions']})")
    ax2.legend()
    fig.savefig(Path(path), dpi=100)


def format_calibration(report: dict) -> str:
    """Two short markdown tables of the calibration figures, for the README."""
    e, s, pv, w = report["energy"], report["soc_drop_per_day"], report["pv"], report["work"]
    m, c = w["model"], w["caltech"]
    share = report["plugged_share_by_hour"]

    def ms(x: dict) -> str:
        return f"{x['mean']:.2f} ± {x['std']:.2f} ({x['p50']:.2f})"

    fleet_rows = [
        ("energy charged per day (kWh), mean ± std", f"{e['charged_kwh_per_day']['mean']:.1f} ± "
                                                     f"{e['charged_kwh_per_day']['std']:.1f}"),
        ("expected daily energy `expected_daily_kwh` (kWh)", f"{e['expected_daily_kwh']:.1f}"),
        ("SOC drop per EV-day: mean / p10 / p50 / p90",
         f"{s['mean']:.1%} / {s['p10']:.1%} / {s['p50']:.1%} / {s['p90']:.1%}"),
        *(
            (f"plugged {h:02d}:00–{h + 1:02d}:00: all (home + work)",
             f"{share['all'][h]:.0%} ({share['home'][h]:.0%} + {share['work'][h]:.0%})")
            for h in (3, 7, 8, 12, 17, 18)
        ),
        (f"clear-sky PV per day, {pv['plant_kwp']:g} kWp (kWh)", f"{pv['clear_day_kwh']:.1f}"),
        (f"mean PV per day, `{pv['source']}` source (kWh)", f"{pv['mean_day_kwh']:.1f}"),
        ("clear-sky PV / fleet daily energy", f"{pv['clear_day_over_fleet_energy']:.2f}"),
        ("room at work plug-in, Σ EVs per day (kWh)", f"{pv['absorbable_at_work_kwh_per_day']['mean']:.1f}"),
        ("clear-sky PV / room at work", f"{pv['clear_day_over_absorbable_at_work']:.2f}"),
    ]
    cc, d, dc = c["commuters"], w["model_minus_caltech"], w["model_minus_caltech_commuters"]
    work_rows = [
        (label, ms(m[k]), ms(c[k]), f"{d[k]['mean']:+.2f}", ms(cc[k]), f"{dc[k]['mean']:+.2f}")
        for label, k in (("arrival hour", "arrival_h"), ("departure hour", "departure_h"),
                         ("stay (h)", "duration_h"))
    ]
    g = c["departure_gap_h"]
    out = [
        f"Fleet model: {report['n_evs']} EVs, days 1–{report['days'] - 1} under `{report['policy']}`.",
        "",
        "| quantity | value |",
        "| --- | --- |",
        *(f"| {a} | {b} |" for a, b in fleet_rows),
        "",
        f"Workplace hours, mean ± std (median): model vs Caltech ACN weekday sessions "
        f"({c['weekday_sessions']} of {c['sessions']}; commuters = arrived before noon and stayed "
        f"≥ {_COMMUTER_MIN_STAY_H:g} h: {c['commuter_sessions']}).",
        "",
        "| | model | Caltech | model − Caltech | Caltech commuters | model − commuters |",
        "| --- | --- | --- | --- | --- | --- |",
        *(f"| {' | '.join(r)} |" for r in work_rows),
        "",
        f"Caltech departure − declared departure ({c['claimed_sessions']} claimed weekday sessions): "
        f"{ms(g)} h, p10 {g['p10']:+.2f} h, p90 {g['p90']:+.2f} h; {g['share_left_early']:.0%} left "
        f"before their declared time, {g['share_left_1h_early']:.0%} more than 1 h before. "
        "(In the model drivers leave exactly when declared.)",
    ]
    return "\n".join(out) + "\n"


# -- the commute fitted to recorded sessions (`evfleet calibrate --sessions FILE --fit`, docs/design.md §9.6) ----


def commuters(df: pd.DataFrame) -> pd.DataFrame:
    """The commuter-like weekday sessions the commute model represents (arrived before noon, stayed ≥ 4 h)."""
    wk = df[df["weekday"]]
    return wk[(wk["arrival_h"] < 12) & (wk["duration_h"] >= _COMMUTER_MIN_STAY_H)]


def fit_commute(config: Config, path: Path | None = None) -> dict:
    """Fit the commute's workplace times and a declared-vs-real departure error to a sessions file's commuters.

    Arrival at work is the home departure plus the trip, so `home_departure_mean_h` is the mean arrival less
    the mean trip (`commute.trip_min_range`), and the spread of the per-EV means is what the arrivals' spread
    leaves after the day-to-day spread (`commute.daily_sd_h`, kept: the data name no drivers) and the trips'
    (uniform); likewise for the work departure. The error is real − declared departure over the commuters that
    declared one. The fitted values come back with the configuration's as `default`, and a `[commute]` TOML
    snippet that `parse_config` accepts.
    """
    df = commuters(caltech_sessions(path))
    if len(df) < 2:
        raise ConfigError(f"{path}: fewer than 2 commuter sessions (weekday, arrived before noon, stayed ≥ "
                          f"{_COMMUTER_MIN_STAY_H:g} h) to fit the commute to")
    c = config.commute
    lo, hi = (x / 60.0 for x in c.trip_min_range)
    trip_mean, trip_var = (lo + hi) / 2, (hi - lo) ** 2 / 12
    daily = c.daily_sd_h**2

    def spread(var: float) -> float:
        return float(np.sqrt(max(0.0, var - daily)))

    arr, dep = df["arrival_h"], df["departure_h"]
    gap = df["gap_h"].dropna()
    fitted = {
        "home_departure_mean_h": float(np.clip(arr.mean() - trip_mean, 0.0, 23.9)),
        "home_departure_sd_h": spread(arr.var(ddof=0) - trip_var),
        "work_departure_mean_h": float(np.clip(dep.mean(), 0.0, 23.9)),
        "work_departure_sd_h": spread(dep.var(ddof=0)),
        "declared_error_mean_h": float(gap.mean()) if len(gap) else 0.0,
        "declared_error_sd_h": float(gap.std(ddof=0)) if len(gap) else 0.0,
    }
    fitted = {k: round(v, 3) for k, v in fitted.items()}
    default = {k: getattr(c, k) for k in fitted}
    snippet = "\n".join([
        f"# `evfleet calibrate --sessions {path if path is not None else CALTECH_CSV} --fit`: the commute fitted to "
        f"{len(df)} commuter sessions", "# (weekday, arrived before noon, stayed >= 4 h); the paper's defaults "
        "stay the defaults without this file.", "[commute]", *(f"{k} = {v}" for k, v in fitted.items()), ""])
    import tomllib

    data = config.model_dump(mode="json")
    data["commute"] |= tomllib.loads(snippet)["commute"]
    fitted_config = parse_config(data)  # a fit the model cannot take is refused here, in one line
    return {"sessions": str(path if path is not None else CALTECH_CSV), "commuter_sessions": len(df),
            "declared_sessions": len(gap), "fitted": fitted, "default": default, "snippet": snippet,
            "config": fitted_config}


def format_fit(fit: dict, model: dict | None = None) -> str:
    """The fit as a markdown table (parameter, the paper's default, fitted); with `model` (a calibration of the
    fitted commute) the model's workplace hours beside the commuters'."""
    rows = [f"| `commute.{k}` | {fit['default'][k]:g} | {v:g} |" for k, v in fit["fitted"].items()]
    out = [f"Commute fitted to {fit['commuter_sessions']} commuter sessions of {fit['sessions']} "
           f"({fit['declared_sessions']} with a declared departure).", "",
           "| parameter | default (paper) | fitted |", "| --- | --- | --- |", *rows]
    if model is not None:
        m, c = model["work"]["model"], model["work"]["caltech"]["commuters"]
        out += ["", "| hour (mean ± std) | fitted model | commuters |", "| --- | --- | --- |"]
        for label, k in (("arrival at work", "arrival_h"), ("departure from work", "departure_h"),
                         ("stay", "duration_h")):
            out.append(f"| {label} | {m[k]['mean']:.2f} ± {m[k]['std']:.2f} | {c[k]['mean']:.2f} ± {c[k]['std']:.2f} |")
    return "\n".join(out) + "\n"
