"""Who charges: the feasible actions and least-laxity dispatch (docs/design.md §3).

The action is a number of EVs; dispatch turns it into the set of EVs that charge. Critical EVs
(U) come first, then the rest of V by laxity, ties by id: so U is inside every feasible action
and every EV meets its target whenever that is physically possible.
"""

from __future__ import annotations

import numpy as np

from common.control.observation import FleetView
from common.control.state import FleetSets


class InfeasibleActionError(ValueError):
    """An action outside H_t = {n_min, …, n_max} was asked for."""


def feasible_actions(n_min: int, n_max: int) -> np.ndarray:
    """H_t = {n_min, …, n_max} (just {0} when nothing can charge)."""
    return np.arange(n_min, n_max + 1)


def priority_order(sets: FleetSets, view: FleetView) -> np.ndarray:
    """Slots of V, most urgent first: critical before the rest, then laxity, then id."""
    idx = np.flatnonzero(sets.can_charge)
    order = np.lexsort((view.tie_rank[idx], sets.laxity_min[idx], ~sets.critical[idx]))
    return idx[order]


def dispatch(sets: FleetSets, view: FleetView, action: int) -> np.ndarray:
    """Boolean mask over slots of the `action` EVs that charge."""
    if not sets.n_min <= action <= sets.n_max:
        raise InfeasibleActionError(f"action {action} is outside H_t = [{sets.n_min}, {sets.n_max}]")
    on = np.zeros(view.n, dtype=bool)
    on[priority_order(sets, view)[:action]] = True
    return on


def predicted_fleet_kw(sets: FleetSets, view: FleetView, steps: int, step_min: int) -> np.ndarray:
    """Fleet power of each action over the next `steps` simulation steps, from the observation.

    Row a is what dispatching a EVs would draw (row 0 is zero); EVs that fill up or leave draw
    less. Shape (n_max + 1, steps).
    """
    order = priority_order(sets, view)
    dt_h = step_min / 60.0
    remaining = view.energy_to_full_kwh[order].copy()
    power = view.max_power_kw[order]
    departure = view.departure_min[order]
    per_ev = np.empty((order.size, steps))
    for s in range(steps):
        here = departure > sets.now_min + s * step_min
        energy = np.where(here, np.minimum(power * dt_h, remaining), 0.0)
        remaining -= energy
        per_ev[:, s] = energy / dt_h
    out = np.zeros((order.size + 1, steps))
    np.cumsum(per_ev, axis=0, out=out[1:])
    return out
