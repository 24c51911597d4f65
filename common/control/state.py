"""The fleet's sets and the state vector (docs/design.md §3–4), built from the observation only.

`fleet_sets` gives V (can charge), U (must charge now), the available and required times and the
laxity of every EV; `build_state` turns them into the features the learner sees. Both read a
`FleetView` — what stations reported — never the simulator's hidden truth.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from common.control.observation import FleetView
from common.model.config import MINUTES_PER_DAY, Case, Config

BASE_FEATURES: tuple[str, ...] = ("t", "n_min", "n_max", "T", "Fr_ave", "Fr_2", "Fr_5", "Fr_10")
PV_FEATURES: tuple[str, ...] = ("I1", "I2")
# Foresight (docs/design.md §4.1): what the signal ahead and the plugged fleet hold, beyond the paper's state.
TRACKING_AHEAD: tuple[str, ...] = ("ref_next_h_kwh", "ref_block_kwh", "ref_day_kwh", "due_block_kwh")
PV_AHEAD: tuple[str, ...] = ("pv_latest_kw", "clear_sky_rest_kwh", "forecast_rest_kwh")
# In every decision's state but read by a learner only when its `features` name them: measured not to earn
# a place in the default set (docs/results/features.md), kept so that the study can be run again.
OPTIONAL_FEATURES: tuple[str, ...] = ("forecast_rest_kwh",)
FLEET_AHEAD: tuple[str, ...] = ("need_kwh", "room_kwh", "due_1h_kwh", "due_2h_kwh", "due_4h_kwh")
DUE_HOURS: tuple[float, ...] = (1.0, 2.0, 4.0)
DUE_WINDOWS_MIN: tuple[float, ...] = tuple(h * 60.0 for h in DUE_HOURS)
_PERCENTILES = (2.0, 5.0, 10.0)
# A need just above a whole number of steps is float noise, not one step more.
_STEP_TOL = 1e-6
LIMIT_TOL_KW = 1e-9  # a sum of EV powers equal to the site limit fits it (float noise is not an excess)


def feature_names(case: Case) -> tuple[str, ...]:
    """The paper's state (docs/design.md §4)."""
    return BASE_FEATURES + PV_FEATURES if case is Case.pv else BASE_FEATURES


def foresight_names(case: Case) -> tuple[str, ...]:
    """The foresight features the controller adds after the paper's state (docs/design.md §4.1)."""
    return (PV_AHEAD if case is Case.pv else TRACKING_AHEAD) + FLEET_AHEAD


def all_feature_names(case: Case) -> tuple[str, ...]:
    """Every feature of a `Decision.state`: the paper's state, then the foresight features."""
    return feature_names(case) + foresight_names(case)


def default_feature_names(case: Case) -> tuple[str, ...]:
    """evfleet's learner's inputs (`features="evfleet"`): every feature of the state but the optional ones."""
    return tuple(n for n in all_feature_names(case) if n not in OPTIONAL_FEATURES)


def whole_steps_min(energy_kwh: np.ndarray, power_kw: np.ndarray, step_min: int) -> np.ndarray:
    """Minutes to deliver `energy_kwh` at `power_kw`, in whole simulation steps (0 where the power is 0)."""
    per_step = power_kw * (step_min / 60.0)
    # Divided only where there is power (no warnings to silence); elsewhere ceil(0 − tol) = −0.0, which the
    # maximum makes 0.0, as 0.0 it was.
    steps = np.divide(energy_kwh, per_step, out=np.zeros(per_step.shape), where=per_step > 0.0)
    steps -= _STEP_TOL
    np.ceil(steps, out=steps)
    np.maximum(steps, 0.0, out=steps)
    steps *= step_min
    return steps


@dataclass(frozen=True)
class FleetSets:
    """V, U and the times behind them at one instant. Arrays over the view's EV slots.

    Under a site power limit (`site.max_kw`, docs/design.md §3.4) `n_fit` is how many EVs of the priority
    order fit under it, each at its max power (a modulating marginal EV at its min): it caps both bounds of
    H_t, and `capped` marks the critical EVs beyond it, which cannot charge now.

    `fixed_kw` is the power of the plugged EVs whose stations do not follow their limits (`FleetView.fixed_kw`):
    they are outside V, their draw is a load the action cannot move, and it comes off the site limit first.
    """

    now_min: int
    can_charge: np.ndarray  # V
    critical: np.ndarray  # U ⊆ V
    available_min: np.ndarray  # t_a (0 where unplugged)
    required_min: np.ndarray  # t_r to the stay's target
    laxity_min: np.ndarray  # t_a − t_r
    limit_kw: float | None = None  # the site's power limit; None: none
    n_fit: int | None = None  # EVs of the priority order that fit under it
    capped: np.ndarray | None = None  # critical EVs the limit keeps from charging
    fixed_kw: float = 0.0  # what the non-followers draw, whatever the action
    rank_laxity_min: np.ndarray | None = None  # the laxity the priority order ranks by (None: `laxity_min`)

    @property
    def rank(self) -> np.ndarray:
        """The laxity the priority order ranks the non-critical EVs by: a driver model's own (§9.7), or t_a − t_r."""
        return self.laxity_min if self.rank_laxity_min is None else self.rank_laxity_min

    @property
    def free_kw(self) -> float | None:
        """The site limit less the fixed load: what the action's EVs may take (None: no limit)."""
        return None if self.limit_kw is None else max(0.0, self.limit_kw - self.fixed_kw)

    # Cached: read many times per decision (bounds, dispatch, the policy), and the sets never change.
    @cached_property
    def n_min(self) -> int:
        n = int(np.count_nonzero(self.critical))
        return n if self.n_fit is None else min(n, self.n_fit)

    @cached_property
    def n_max(self) -> int:
        n = int(np.count_nonzero(self.can_charge))
        return n if self.n_fit is None else min(n, self.n_fit)

    @property
    def n_capped(self) -> int:
        return 0 if self.capped is None else int(np.count_nonzero(self.capped))


def fleet_sets(view: FleetView, now_min: int, config: Config,
               rank_departure_min: np.ndarray | None = None) -> FleetSets:
    """The sets at `now_min`. `rank_departure_min`: the departures the priority order ranks by where they are not
    the planned ones (a driver model's, docs/design.md §9.7); None: the view's."""
    step, control = config.time.sim_step_min, config.time.control_step_min
    plugged = view.plugged & view.known
    t_a = np.where(plugged, view.departure_min - now_min, 0.0)
    t_r = np.where(plugged, whole_steps_min(view.energy_needed_kwh, view.max_power_kw, step), 0.0)
    laxity = t_a - t_r
    rank = None if rank_departure_min is None else np.where(plugged, rank_departure_min - now_min, 0.0) - t_r
    can = plugged & (view.energy_to_full_kwh > 0.0) & (view.max_power_kw > 0.0)
    # A station that does not do as told is not counted on (docs/ocpp.md, the closed loop): a non-drawing EV
    # leaves H_t, a non-follower's metered power is a fixed load.
    fixed = 0.0
    if np.count_nonzero(view.not_following) or np.count_nonzero(view.not_drawing):
        deaf = plugged & view.not_following
        can &= ~(deaf | view.not_drawing)
        fixed = float(view.fixed_kw[deaf].sum()) if np.count_nonzero(deaf) else 0.0
    critical = can & (view.energy_needed_kwh > 0.0) & (laxity <= control)
    limit = config.site.max_kw
    if limit is None:
        return FleetSets(now_min, can, critical, t_a, t_r, laxity, rank_laxity_min=rank, fixed_kw=fixed)
    # The site limit: the priority order (dispatch's: U first, then laxity, then id) at max power fills it;
    # the first EV that no longer fits ends every action. A modulating marginal EV fits at its minimum.
    idx = np.flatnonzero(can)
    by = laxity if rank is None else rank
    order = idx[np.lexsort((view.tie_rank[idx], by[idx], ~critical[idx]))]
    full = view.max_power_kw[order]
    least = np.where(view.modulating[order] & ~critical[order], view.min_power_kw[order], full)
    before = np.concatenate([[0.0], np.cumsum(full)[:-1]])
    free = limit - fixed if fixed else limit
    over = np.flatnonzero(before + least > free + LIMIT_TOL_KW)
    fit = int(over[0]) if over.size else int(order.size)
    capped = np.zeros(view.n, dtype=bool)
    capped[order[fit:]] = critical[order[fit:]]
    return FleetSets(now_min, can, critical, t_a, t_r, laxity, float(limit), fit, capped, rank_laxity_min=rank,
                     fixed_kw=fixed)


def fill_under(power_kw: np.ndarray, headroom_kw: float) -> np.ndarray:
    """Which of `power_kw` (in priority order) fit under `headroom_kw` when taken in order, the first that does
    not fit ending the run (as `fleet_sets` fills the limit)."""
    over = np.flatnonzero(np.cumsum(power_kw) > headroom_kw + LIMIT_TOL_KW)
    fit = np.ones(power_kw.size, dtype=bool)
    if over.size:
        fit[over[0]:] = False
    return fit


class PVHistory:
    """The PV samples the aggregator has seen, newest last, for `I1` (energy of the past hour)."""

    def __init__(self, config: Config) -> None:
        self.step_h = config.time.sim_step_min / 60.0
        self._samples: deque[float] = deque(maxlen=max(1, 60 // config.time.sim_step_min))

    def push(self, kw: float) -> None:
        self._samples.append(float(kw))

    def latest_kw(self) -> float:
        return self._samples[-1] if self._samples else 0.0

    def past_hour_kwh(self) -> float:
        return sum(self._samples) * self.step_h

    def clear(self) -> None:
        self._samples.clear()


def percentiles(x: np.ndarray, q: tuple[float, ...]) -> list[float]:
    """`np.percentile(x, q).tolist()` (linear), bit for bit, for a 1-D float array: one sort and a few float
    operations instead of numpy's general machinery (a fifth of a 100-EV decision went there).

    The same steps as numpy's `_quantile` and `_lerp`: virtual index (n − 1)·q/100, its floor and the next
    index (both the last where the index is at or past it), weight = index − floor, and a + (b − a)·w, or
    b − (b − a)·(1 − w) when w ≥ ½. An array holding NaN goes to numpy (NaN wherever it is)."""
    s = np.sort(x)
    n = s.size
    if n == 0 or s[-1] != s[-1]:  # NaN sorts last
        return np.percentile(x, q).tolist()
    out = []
    for p in q:
        v = (n - 1) * (p / 100)  # numpy: true_divide(q, 100), then (n − 1) × it
        lo = math.floor(v)
        if v >= n - 1:
            lo = hi = -1
        else:
            hi = lo + 1
        w = v - lo
        a, b = float(s[lo]), float(s[hi])
        d = b - a
        out.append(b - d * (1 - w) if w >= 0.5 else a + d * w)
    return out


def build_state(view: FleetView, sets: FleetSets, config: Config, case: Case,
                pv: PVHistory | None = None, forecast_class: int | None = None,
                minute_of_day: float | None = None) -> np.ndarray:
    """The state s_t = (t, n_min, n_max, T, Fr_ave, Fr_2, Fr_5, Fr_10[, I1, I2]); `t` is `minute_of_day` (the
    site's wall clock, docs/design.md §2), by default the minutes since the last multiple of 24 h."""
    return np.asarray(state_values(view, sets, config, case, pv, forecast_class, minute_of_day), dtype=np.float64)


def state_values(view: FleetView, sets: FleetSets, config: Config, case: Case, pv: PVHistory | None = None,
                 forecast_class: int | None = None, minute_of_day: float | None = None) -> list[float]:
    """`build_state` as a list of floats (the controller appends the foresight features before making one array)."""
    known = view.known
    step = config.time.sim_step_min
    every = np.count_nonzero(known) == view.n  # the in-process fleet's view, after its first report
    to_full, max_kw = (view.energy_to_full_kwh, view.max_power_kw) if every else (
        view.energy_to_full_kwh[known], view.max_power_kw[known])
    to_full_min = whole_steps_min(to_full, max_kw, step)
    freedom = np.ones(view.n)
    v = sets.can_charge
    # t_a < one step happens only with a late driver still plugged; one step keeps Fr finite.
    t_a = np.maximum(sets.available_min[v], step)
    freedom[v] = (t_a - sets.required_min[v]) / t_a
    if not every:
        freedom = freedom[known]
    if freedom.size:
        fr_ave = float(np.add.reduce(freedom)) / freedom.size  # = freedom.mean(), bit for bit
        tails = percentiles(freedom, _PERCENTILES)
    else:
        fr_ave, tails = 1.0, [1.0] * len(_PERCENTILES)
    t = float(sets.now_min % MINUTES_PER_DAY) if minute_of_day is None else float(minute_of_day)
    values = [t, sets.n_min, sets.n_max, float(np.add.reduce(to_full_min)), fr_ave, *tails]
    if case is Case.pv:
        if pv is None or forecast_class is None:
            raise ValueError("the PV case needs the PV history and the day's forecast class")
        values += [pv.past_hour_kwh(), float(forecast_class)]
    return values


def block_steps(reference_ahead_kw: np.ndarray) -> int:
    """Steps from now until the reference leaves its current level (or the day ends)."""
    ref = np.asarray(reference_ahead_kw, dtype=np.float64)
    changes = np.flatnonzero(ref != ref[0])
    return int(changes[0]) if changes.size else int(ref.size)


def tracking_ahead(reference_ahead_kw: np.ndarray, step_h: float, due_block_kwh: float,
                   block: int | None = None) -> list[float]:
    """(ref_next_h_kwh, ref_block_kwh, ref_day_kwh, due_block_kwh) from the reference of today's steps from now on.

    `reference_ahead_kw[0]` is the current step and the last entry the day's last step. The block is
    the run of steps at the current level (`block_steps`, or `block` when known): the energy still to come
    before the reference changes, beside the energy the EVs must get before then (`due_kwh` over the block).
    """
    ref = np.asarray(reference_ahead_kw, dtype=np.float64)
    hour = max(1, round(1.0 / step_h))
    end = block_steps(ref) if block is None else block
    return [float(ref[:hour].sum() * step_h), float(ref[:end].sum() * step_h), float(ref.sum() * step_h),
            float(due_block_kwh)]


def pv_ahead(latest_kw: float, clear_sky_rest_kw: np.ndarray, step_h: float, index: float = 1.0) -> list[float]:
    """(pv_latest_kw, clear_sky_rest_kwh, forecast_rest_kwh): the last PV sample, the plant's clear-sky energy
    until midnight, and that energy times the day's forecast class's clear-sky index (the MPC's forecast)."""
    rest = float(np.sum(clear_sky_rest_kw) * step_h)
    return [float(latest_kw), rest, rest * float(index)]


def due_kwh(view: FleetView, sets: FleetSets, step_min: int, within_min: float) -> float:
    """Energy the plugged EVs must get within `within_min` for every declared departure to be met: the part
    of each need that charging at full power from then on until the departure could not cover (in
    whole steps, as dispatch charges them). It makes a crunch of deadlines visible before it comes."""
    return due_kwh_within(view, sets, step_min, (within_min,))[0]


def due_kwh_within(view: FleetView, sets: FleetSets, step_min: int, within_min: tuple[float, ...]) -> list[float]:
    """`due_kwh` for several windows at once: what they share is computed once, the windows as rows of one
    array (row sums are the 1-D sums bit for bit: each row is contiguous, summed pairwise alike)."""
    need = view.energy_needed_kwh
    v = (sets.can_charge & (need > 0.0)).nonzero()[0]  # indices: four reads of the same EVs
    if not v.size:
        return [0.0] * len(within_min)
    need = need[v]
    step_kwh = view.max_power_kw[v] * step_min / 60.0
    steps_needed = np.ceil(need / np.maximum(step_kwh, 1e-12) - _STEP_TOL)
    steps_here = np.floor(np.maximum(sets.available_min[v], 0.0) / step_min + _STEP_TOL)
    windows = np.array([w / step_min for w in within_min])[:, None]
    later = np.maximum(0.0, steps_here - windows)  # whole steps left after each window
    return np.add.reduce(np.minimum(np.maximum(0.0, steps_needed - later) * step_kwh, need), axis=1).tolist()


def fleet_ahead(view: FleetView, sets: FleetSets, step_min: int, due: list[float] | None = None) -> list[float]:
    """(need_kwh, room_kwh, due_1h_kwh, due_2h_kwh, due_4h_kwh) of the plugged EVs: the energy they still
    need for their targets, their room to full, and what of the need is due within 1, 2 and 4 hours (`due`:
    those three already computed, `due_kwh_within` of `DUE_WINDOWS_MIN`)."""
    plugged = view.plugged & view.known
    out = [float(view.energy_needed_kwh[plugged].sum()), float(view.energy_to_full_kwh[plugged].sum())]
    return out + (due if due is not None else due_kwh_within(view, sets, step_min, DUE_WINDOWS_MIN))
