"""What a sessions replay leaves behind (docs/design.md §9.6): `sessions.csv`, `sessions.json`, and the
real-driver figures in `summary.json` under `"sessions"`.

Whoever owns the fleet's truth writes them: `evfleet simulate` from its `FleetSim`, the simulated
stations of `evfleet up` from theirs (then `up` adds the block to the aggregator's `summary.json`).
The figures are a function of the replay and what each session was delivered, so both are equal
whenever the trajectories are.
"""

from __future__ import annotations

import csv
import json
from datetime import datetime
from pathlib import Path

import numpy as np

from common.model.config import Config
from common.model.sessions import SessionFleet, drivers_summary, outcomes

SESSIONS_CSV = "sessions.csv"
SESSIONS_JSON = "sessions.json"
_CSV_HEAD = ("session_id", "station_id", "arrival", "declared_departure", "departure", "assumed", "requested_kwh",
             "delivered_kwh", "reach_kwh", "real_site_delivered_kwh", "category", "shortfall_kwh")


def _local(config: Config, minutes: int) -> str:
    cal = config.time.calendar()
    return datetime.fromtimestamp(cal.epoch_s + 60.0 * int(minutes), cal.zone).isoformat()


def sessions_block(fleet: SessionFleet, config: Config, days: int) -> dict:
    """The real-driver figures of the sessions that left within the run's `days` local days."""
    end = config.time.calendar().day_start_min(days)
    o = outcomes(fleet.replay, fleet.delivered_kwh, config.time.sim_step_min, 0.0, end)
    step = config.time.sim_step_min
    block = drivers_summary(fleet.replay, o, step)
    arrived = fleet.replay.arrive_min < end
    block["still_plugged"] = int(np.count_nonzero(arrived & (fleet.replay.depart_min >= end)))
    block["file"] = str(config.fleet.sessions_file)
    cal = config.time.calendar()
    block["per_day"] = [  # by the local day the drivers left on
        {"day": d, **drivers_summary(fleet.replay, outcomes(fleet.replay, fleet.delivered_kwh, step,
                                                            cal.day_start_min(d), cal.day_start_min(d + 1)), step)}
        for d in range(days)]
    return block


def write_sessions_files(fleet: SessionFleet, config: Config, days: int, out_dir: Path) -> dict:
    """`sessions.csv` (one row per session that left in the run) and `sessions.json` (the block) into `out_dir`."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    r, step = fleet.replay, config.time.sim_step_min
    end = config.time.calendar().day_start_min(days)
    o = outcomes(r, fleet.delivered_kwh, step, 0.0, end)
    with (out_dir / SESSIONS_CSV).open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(_CSV_HEAD)
        for j, i in enumerate(o.index.tolist()):
            cat = ("left_early" if o.left_early_kwh[j] > 0 else "controller" if o.controller_kwh[j] > 0
                   else "unreachable" if o.unreachable_kwh[j] > 0 else "served")
            w.writerow([r.session_id[i], r.stations[r.slot[i]], _local(config, r.arrive_min[i]),
                        _local(config, r.declared_min[i]), _local(config, r.depart_min[i]), bool(r.assumed[i]),
                        f"{o.requested_kwh[j]:.6g}", f"{o.delivered_kwh[j]:.6g}", f"{o.reach_kwh[j]:.6g}",
                        f"{r.real_delivered_kwh[i]:.6g}", cat, f"{o.shortfall_kwh[j]:.6g}"])
    block = sessions_block(fleet, config, days)
    (out_dir / SESSIONS_JSON).write_text(json.dumps(block, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return block


def attach_sessions(summary_path: Path, block: dict) -> None:
    """Add the real-driver block to a `summary.json` (as `common.sim.results.write_summary` formats it)."""
    path = Path(summary_path)
    data = json.loads(path.read_text(encoding="utf-8"))
    data["sessions"] = block
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")


def attach_sessions_file(out_dir: Path) -> bool:
    """`evfleet up`: the stations' `sessions.json` into the aggregator's `summary.json`; False when there is none."""
    out_dir = Path(out_dir)
    block_path, summary = out_dir / SESSIONS_JSON, out_dir / "summary.json"
    if not (block_path.is_file() and summary.is_file()):
        return False
    attach_sessions(summary, json.loads(block_path.read_text(encoding="utf-8")))
    return True


def plot_week(trace: dict[str, np.ndarray], block: dict, config: Config, path: Path, title: str) -> None:
    """The run's fleet power against its signal, step by step (a week or what was run), with the real-driver
    figures in the title."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 4), layout="constrained")
    ax = fig.subplots()
    h = np.arange(trace["fleet_kw"].size) * config.time.sim_step_min / 60.0
    ax.step(h, trace["signal_kw"], where="post", color="0.4", label="signal (reference or PV)")
    ax.step(h, trace["fleet_kw"], where="post", color="C0", label="fleet")
    ax.set(xlabel="hours from the start", ylabel="kW", xlim=(0, max(h[-1], 1) if h.size else 1))
    share = block.get("delivered_share")
    ax.set_title(f"{title}: {block['sessions']} sessions, delivered {share:.0%} of requested; shortfall left early "
                 f"{block['left_early_kwh']:.0f} / controller {block['controller_kwh']:.0f} / unreachable "
                 f"{block['unreachable_kwh']:.0f} kWh; {block['overstays']} overstays" if share is not None
                 else title, fontsize=9)
    ax.legend(loc="upper right")
    fig.savefig(Path(path), dpi=100)
