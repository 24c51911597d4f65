"""Rewards and the reference curves of the three cases (docs/design.md §5).

Tracking cases (load, ramp): r = −(P_ref − P)² per simulation step, kW². PV case:
r = min(PV, P), kW. Both references spread the fleet's expected daily energy E over the day.
"""

from __future__ import annotations

import numpy as np

from common.model.config import MINUTES_PER_DAY, Case, Config


def _step_means(levels: list[tuple[float, float, float]], config: Config) -> np.ndarray:
    """Step-mean of a piecewise-constant kW curve given as (start_h, end_h, kW) pieces."""
    step = config.time.sim_step_min
    lo = np.arange(0, MINUTES_PER_DAY, step, dtype=np.float64)
    hi = lo + step
    out = np.zeros(lo.size)
    for start_h, end_h, kw in levels:
        overlap = np.clip(np.minimum(hi, end_h * 60) - np.maximum(lo, start_h * 60), 0.0, None)
        out += kw * overlap / step
    return out


def reference_kw(config: Config, case: Case, expected_daily_kwh: float) -> np.ndarray:
    """The day's reference P_ref per simulation step, kW; it carries `expected_daily_kwh`."""
    e = expected_daily_kwh
    if case is Case.load:
        pieces = [(b.start_h, b.end_h, b.share * e / (b.end_h - b.start_h)) for b in config.load.blocks]
    elif case is Case.ramp:
        r = config.ramp
        drop_h = r.drop_end_h - r.drop_start_h
        level = e / (24.0 - drop_h + r.drop_fraction * drop_h)
        pieces = [(0.0, 24.0, level), (r.drop_start_h, r.drop_end_h, (r.drop_fraction - 1.0) * level)]
    else:
        raise ValueError(f"case {case.value!r} has no reference curve")
    return _step_means(pieces, config)


def reward(case: Case, fleet_kw: np.ndarray | float, signal_kw: np.ndarray | float) -> np.ndarray:
    """Per-step reward; `signal_kw` is the reference (tracking) or the PV output (pv)."""
    fleet = np.asarray(fleet_kw, dtype=np.float64)
    if case is Case.pv:
        return np.minimum(signal_kw, fleet)
    return -np.square(np.asarray(signal_kw) - fleet)
