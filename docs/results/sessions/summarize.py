"""The held-out weeks of docs/results/sessions, paired: `python docs/results/sessions/summarize.py DIR`.

Reads every `load_*.json` (an `evfleet evaluate --sessions` run) in DIR and writes `summary.md` and
`summary.json`: per week and over the weeks, each policy's tracking error on the day-ahead curve as a multiple
of greedy's and of MPC's (declared departures) and of the best heuristic with the driver model, the left-early
gap closed (between greedy on declared departures and charging at once), deadline misses, and the driver
model's calibration.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

POLICIES = ("fqi+drivers", "fqi", "mpc+drivers", "mpc", "greedy+drivers", "greedy", "uncontrolled")


def week(path: Path) -> dict:
    data = json.loads(path.read_text())
    err = {p["name"]: -p["reward_mean"] * data["days"] for p in data["policies"]}
    misses = {p["name"]: p["deadline_misses"] for p in data["policies"]}
    drivers = data["drivers"]
    g, u = drivers["greedy"]["left_early_kwh"], drivers["uncontrolled"]["left_early_kwh"]
    best = min(err[n] for n in ("greedy+drivers", "mpc+drivers") if n in err)
    rows = {}
    for name in POLICIES:
        if name not in err:
            continue
        rows[name] = {"tracking_kw2": err[name], "vs_greedy": err[name] / err["greedy"],
                      "vs_mpc": err[name] / err["mpc"],
                      "vs_best_with_drivers": err[name] / best,
                      "left_early_kwh": drivers[name]["left_early_kwh"],
                      "gap_closed": (g - drivers[name]["left_early_kwh"]) / (g - u) if g > u else None,
                      "controller_kwh": drivers[name]["controller_kwh"], "deadline_misses": misses[name],
                      "unreachable": drivers[name]["unreachable"]}
    cal = data.get("driver_model")
    return {"week": path.stem, "days": data["days"], "rows": rows,
            "calibration": None if cal is None else {t: {k: cal[t][k] for k in ("pinball", "pinball_declared",
                                                                                 "skill", "coverage_error")}
                                                     for t in ("stay_h", "energy_kwh") if t in cal}}


def stat(values: list) -> str:
    a = np.array([v for v in values if v is not None], dtype=float)
    return "—" if not a.size else f"{a.mean():.2f} [{a.min():.2f}, {a.max():.2f}]"


def main() -> None:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent)
    weeks = [week(p) for p in sorted(out.glob("load_*.json"))]
    lines = ["# Held-out weeks, paired (the load case on the day-ahead curve)", "",
             f"`python docs/results/sessions/summarize.py` over {', '.join(w['week'] for w in weeks)} "
             "(`bash docs/results/sessions/run.sh`). Tracking: the squared error on the day-ahead curve as a multiple "
             "of greedy's and MPC's on declared departures, and of the better of greedy+drivers and mpc+drivers; "
             "gap closed: the share of the left-early shortfall between greedy (declared departures) and charging at "
             "once that the policy closes; controller kWh: what stays that lasted to their declared departure were "
             "left short (deadline misses count the unreachable requests too). Mean over the weeks [min, max].", "",
             "| policy | tracking ÷ greedy | tracking ÷ MPC | ÷ best heuristic with drivers | gap closed | "
             "controller kWh |", "| --- | --- | --- | --- | --- | --- |"]
    for name in POLICIES:
        per = [w["rows"][name] for w in weeks if name in w["rows"]]
        if not per:
            continue
        lines.append(f"| {name} | {stat([r['vs_greedy'] for r in per])} | {stat([r['vs_mpc'] for r in per])} | "
                     f"{stat([r['vs_best_with_drivers'] for r in per])} | {stat([r['gap_closed'] for r in per])} | "
                     f"{sum(r['controller_kwh'] for r in per):.1f} |")
    lines += ["", "Per week:", "",
              "| week | policy | tracking kW² | ÷ greedy | ÷ MPC | gap closed | left early kWh |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for w in weeks:
        for name, r in w["rows"].items():
            gap = "—" if r["gap_closed"] is None else f"{r['gap_closed']:.0%}"
            lines.append(f"| {w['week']} | {name} | {r['tracking_kw2']:,.0f} | {r['vs_greedy']:.2f} | "
                         f"{r['vs_mpc']:.2f} | {gap} | {r['left_early_kwh']:,.1f} |")
    lines += ["", "Driver model on the weeks' stays (fitted on the stays before each):", "",
              "| week | real stay: pinball (declared) | coverage off by | energy: pinball (request) "
              "| coverage off by |",
              "| --- | --- | --- | --- | --- |"]
    for w in weeks:
        c = w["calibration"]
        if c:
            s, e = c["stay_h"], c.get("energy_kwh")
            lines.append(f"| {w['week']} | {s['pinball']:.3f} ({s['pinball_declared']:.3f}) | "
                         f"{s['coverage_error']:.0%} | "
                         + (f"{e['pinball']:.3f} ({e['pinball_declared']:.3f}) | {e['coverage_error']:.0%} |"
                            if e else "— | — |"))
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(json.dumps(weeks, indent=2) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
