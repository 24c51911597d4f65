"""Who charges, and at how many kW: the feasible actions and least-laxity dispatch (docs/design.md §3.4).

The action is a number of EVs; dispatch turns it into the set of EVs that charge. Critical EVs
(U) come first, then the rest of V by laxity, ties by id: so U is inside every feasible action
and every EV meets its target whenever that is physically possible. Each EV charges at its own
`max_power_kw` (stations differ: 3.7 to 22 kW), so action a means the power of the first a EVs
of that order. Where the marginal EV — the a-th — sits on a modulating station and is not
critical, it takes only what is left of the decision's target (`FleetView.target_kw`, the signal
over the control step) after the a−1 before it, within its [min, max]: the fleet can then land
between two on/off levels. With on/off stations only (the paper's fleet) nothing is modulated.
"""

from __future__ import annotations

import numpy as np

from common.control.observation import FleetView
from common.control.state import FleetSets

_NONE = np.zeros(0, dtype=np.intp)


class InfeasibleActionError(ValueError):
    """An action outside H_t = {n_min, …, n_max} was asked for."""


def feasible_actions(n_min: int, n_max: int) -> np.ndarray:
    """H_t = {n_min, …, n_max} (just {0} when nothing can charge)."""
    return np.arange(n_min, n_max + 1)


def priority_order(sets: FleetSets, view: FleetView) -> np.ndarray:
    """Slots of V, most urgent first: critical before the rest, then laxity (`FleetSets.rank`), then id.

    Read-only, and kept with the sets for the same view and tie ranks (a decision's dispatch, its kW limits and its
    prediction all read it): the sets of a decision are made, read and dropped within one step of the loop, while
    the view stands still."""
    cached = sets.__dict__.get("_priority")
    if cached is not None and cached[0] is view and cached[1] is view.tie_rank:
        return cached[2]
    idx = np.flatnonzero(sets.can_charge)
    order = idx[np.lexsort((view.tie_rank[idx], sets.rank[idx], ~sets.critical[idx]))]
    order.flags.writeable = False
    sets.__dict__["_priority"] = (view, view.tie_rank, order)  # a frozen dataclass: its fields stay as made
    return order


def dispatch(sets: FleetSets, view: FleetView, action: int) -> np.ndarray:
    """Boolean mask over slots of the `action` EVs that charge."""
    if not sets.n_min <= action <= sets.n_max:
        raise InfeasibleActionError(f"action {action} is outside H_t = [{sets.n_min}, {sets.n_max}]")
    on = np.zeros(view.n, dtype=bool)
    on[priority_order(sets, view)[:action]] = True
    return on


def band_kw(sets: FleetSets, view: FleetView) -> tuple[float, float]:
    """The power band of H_t in kW: the first n_min and the first n_max EVs of the priority order at their max,
    within the site's limit, on top of the non-followers' fixed load. What the site can be asked for over the
    control step (a portfolio splits on it)."""
    power = np.cumsum(view.max_power_kw[priority_order(sets, view)])
    lo = float(power[sets.n_min - 1]) if sets.n_min > 0 else 0.0
    hi = float(power[sets.n_max - 1]) if sets.n_max > 0 else 0.0
    free = sets.free_kw
    if free is not None:
        lo, hi = min(lo, free), min(hi, free)
    if sets.fixed_kw:
        lo, hi = lo + sets.fixed_kw, hi + sets.fixed_kw
    return lo, hi


def marginal_kw(sets: FleetSets, view: FleetView, order: np.ndarray, target_kw: float | None) -> np.ndarray:
    """For each position j of `order`, the kW its EV is commanded when it is the marginal one (action j+1):
    its max power, or — on a modulating station, not critical, with a target — what is left of the target
    after the fixed load and the j EVs before it at their max, within [min, max]."""
    power = view.max_power_kw[order]
    if not np.count_nonzero(view.modulating):  # on/off stations only (the paper's fleet): nobody modulates
        return power
    eligible = view.modulating[order] & ~sets.critical[order]
    limit = sets.free_kw
    if target_kw is not None and sets.fixed_kw:
        target_kw = target_kw - sets.fixed_kw  # the fleet's target less what the non-followers draw anyway
    if limit is not None:  # under the site limit the marginal EV fills up to the target or the limit, whichever first
        target_kw = limit if target_kw is None else min(target_kw, limit)
    if target_kw is None or not eligible.any():
        return power
    before = np.concatenate([[0.0], np.cumsum(power)[:-1]])
    share = np.clip(target_kw - before, view.min_power_kw[order], power)
    return np.where(eligible, share, power)


def commanded_kw(sets: FleetSets, view: FleetView, action: int, target_kw: float | None = None) -> np.ndarray:
    """The kW limit of every slot for `action`: max power for the EVs on, the marginal EV's share where it
    modulates (`marginal_kw`), 0 for the others."""
    if not sets.n_min <= action <= sets.n_max:
        raise InfeasibleActionError(f"action {action} is outside H_t = [{sets.n_min}, {sets.n_max}]")
    out = np.zeros(view.n)
    if action == 0:
        return out
    order = priority_order(sets, view)[:action]
    out[order] = view.max_power_kw[order]
    out[order[-1]] = marginal_kw(sets, view, order, target_kw)[-1]
    return out


def _draw(power: np.ndarray, remaining: np.ndarray, departure: np.ndarray, now_min: int, steps: int,
          step_min: int) -> np.ndarray:
    """kW each EV draws per step at `power` until it is full or leaves: (EVs, steps)."""
    dt_h = step_min / 60.0
    remaining = remaining.copy()
    per_ev = np.empty((power.size, steps))
    step_kwh = power * dt_h
    for s in range(steps):
        here = departure > now_min + s * step_min
        energy = np.where(here, np.minimum(step_kwh, remaining), 0.0)
        remaining -= energy
        per_ev[:, s] = energy / dt_h
    return per_ev


def predicted_fleet_kw(sets: FleetSets, view: FleetView, steps: int, step_min: int,
                       target_kw: float | None = None) -> np.ndarray:
    """Fleet power of each action over the next `steps` simulation steps, from the observation.

    Row a is what dispatching a EVs would draw (row 0 is zero): the first a−1 at their max, the a-th at
    its commanded kW (a modulating marginal EV's share of the target; `target_kw` None: the view's).
    EVs that fill up or leave draw less. Every row adds the non-followers' fixed load (`FleetSets.fixed_kw`).
    Shape (n_max + 1, steps). For on/off stations, row a is the first a EVs at max, exactly.
    """
    if target_kw is None:
        target_kw = view.target_kw
    order = priority_order(sets, view)
    remaining = view.energy_to_full_kwh[order]
    departure = view.departure_min[order]
    power = view.max_power_kw[order]
    per_ev = _draw(power, remaining, departure, sets.now_min, steps, step_min)
    out = np.zeros((order.size + 1, steps))
    np.cumsum(per_ev, axis=0, out=out[1:])
    marginal = marginal_kw(sets, view, order, target_kw)
    modulated = _NONE if marginal is power else (marginal != power).nonzero()[0]
    if modulated.size:  # row j+1 is the j EVs before at max (row j) plus EV j at its share
        share = _draw(marginal[modulated], remaining[modulated], departure[modulated], sets.now_min, steps,
                      step_min)
        out[modulated + 1] = out[modulated] + share
    if sets.fixed_kw:
        out += sets.fixed_kw
    return out
