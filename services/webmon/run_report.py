"""`evfleet report RUN_DIR --out report.html`: a finished run as one self-contained HTML file.

The run's `summary.json` (per-day and total figures, the configuration) and `trace.csv` (one row per
simulation step) fill the live page's template (`services.webmon.page`): the same chart, tiles and day
table, with a day selector, the assets inlined and the data embedded — no URL is fetched when the
file is opened.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from common.model.config import Config, ConfigError, parse_config
from services.webmon.page import inline_page
from services.webmon.state import fleet_power_kw

INT_COLUMNS = ("day", "step", "minute", "n_min", "n_max", "action", "forced", "n_plugged", "n_charging")
FLOAT_COLUMNS = ("fleet_kw", "reward")


class ReportError(ValueError):
    """A run directory that cannot be reported; the message is one line naming what is wrong."""


def _read_summary(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ReportError(f"cannot read {path}: {getattr(exc, 'strerror', None) or exc}") from None
    except json.JSONDecodeError as exc:
        raise ReportError(f"{path} is not JSON: {exc.msg} at line {exc.lineno}") from None
    if not isinstance(data, dict):
        raise ReportError(f"{path}: not a run summary (a JSON object with case, policy, per_day)")
    missing = [k for k in ("case", "policy", "per_day") if k not in data]
    if missing:
        raise ReportError(f"{path}: not a run summary (no {', '.join(missing)})")
    if not isinstance(data["per_day"], list) or not all(isinstance(d, dict) for d in data["per_day"]):
        raise ReportError(f"{path}: per_day is not a list of day summaries")
    return data


def _read_trace(path: Path) -> tuple[str, list[dict]]:
    """The trace's signal column (`pv_kw` or `reference_kw`) and its rows as the page's points."""
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            header = reader.fieldnames or []
            signal = next((c for c in ("pv_kw", "reference_kw") if c in header), None)
            missing = [c for c in (*INT_COLUMNS, *FLOAT_COLUMNS) if c not in header]
            if signal is None or missing:
                raise ReportError(f"{path}: not a run trace (no {', '.join(missing or ['pv_kw or reference_kw'])})")
            rows = []
            for line, row in enumerate(reader, start=2):
                try:
                    point = {c: int(row[c]) for c in INT_COLUMNS}
                    point |= {c: float(row[c]) for c in FLOAT_COLUMNS}
                    point["signal_kw"] = float(row[signal])
                except (TypeError, ValueError):
                    raise ReportError(f"{path}, line {line}: not a number where one is due") from None
                if not all(math.isfinite(point[c]) for c in ("fleet_kw", "reward", "signal_kw")):
                    raise ReportError(f"{path}, line {line}: a value that is not finite")
                rows.append(point)
    except OSError as exc:
        raise ReportError(f"cannot read {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ReportError(f"{path}: not a text file") from None
    return signal, rows


def _clean(value: object) -> object:
    """JSON-safe: NaN and infinities (never in a sound run, but a report must not fail on them) as null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    return value


def report_data(run_dir: Path) -> dict:
    """What the report page draws, from `run_dir`'s `summary.json` and `trace.csv`; `ReportError` otherwise."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise ReportError(f"no such directory {run_dir}")
    if not run_dir.is_dir():
        raise ReportError(f"{run_dir} is not a directory (give the run's --out directory)")
    summary_path, trace_path = run_dir / "summary.json", run_dir / "trace.csv"
    if not summary_path.is_file():
        raise ReportError(f"{run_dir} has no summary.json: not a finished run (simulate, up or aggregator --out)")
    if not trace_path.is_file():
        raise ReportError(f"{run_dir} has no trace.csv: not a finished run (simulate, up or aggregator --out)")
    summary = _read_summary(summary_path)
    signal, rows = _read_trace(trace_path)
    note = ""
    try:
        config = parse_config(summary["config"]) if isinstance(summary.get("config"), dict) else Config()
    except ConfigError as exc:  # a run of another version: the chart still draws, on the default time grid
        config, note = Config(), f"its configuration could not be read ({exc}); defaults used for P and the zone"
    calendar = config.time.calendar()
    charts: dict[int, list[dict]] = {}
    for point in rows:
        charts.setdefault(point["day"], []).append(point)
    days = [{**d, "steps_seen": len(charts.get(int(d.get("day", -1)), [])), "partial": False}
            for d in summary["per_day"]]
    return _clean({
        "kind": "report",
        "zone": config.time.timezone,
        "step_min": config.time.sim_step_min,
        "p_kw": fleet_power_kw(config),
        "signal": "pv" if signal == "pv_kw" else "reference",
        "run": {k: summary.get(k) for k in ("case", "policy", "seed", "n_evs", "days", "config_digest",
                                            "expected_daily_kwh", "total")} | {"source": run_dir.name},
        "charts": [{"day": d, "points": pts, "minutes": _day_minutes(calendar, d)}
                   for d, pts in sorted(charts.items())],
        "days": days,
        "note": note,
    })


def _day_minutes(calendar, day: int) -> int:
    try:
        return int(calendar.day_minutes(day))
    except (ValueError, OverflowError):
        return 1440


def write_html(data: dict, out: Path) -> Path:
    """The report page of `data` (`report_data`) written to the file `out`; return it."""
    html = inline_page(data)
    out = Path(out)
    try:
        out.write_text(html, encoding="utf-8")
    except OSError as exc:
        raise ReportError(f"--out: cannot write {out}: {exc.strerror or exc}") from None
    return out
