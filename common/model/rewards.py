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


def step_reward(case: Case, fleet_kw: float, signal_kw: float) -> float:
    """`float(reward(case, fleet_kw, signal_kw))` of one step, in Python floats (the same IEEE operations, without
    building arrays: the simulator takes one per simulation step)."""
    fleet, signal = float(fleet_kw), float(signal_kw)
    if case is Case.pv:  # np.minimum: the signal where it is smaller or NaN, else the fleet (so ±0 as numpy has it)
        return signal if signal < fleet or signal != signal else fleet
    d = signal - fleet
    return -(d * d)
