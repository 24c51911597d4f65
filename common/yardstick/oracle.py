"""The all-knowing oracle (docs/design.md §7, the paper's "benchmark optimizer").

It knows every trip, deadline, PV sample and reference value of the horizon and solves the whole
horizon as one program. Its inputs are the simulator's own truth: `build_horizon` runs the same
`Fleet` over the horizon without charging and records, per EV, its stays (plug-in step, departure
step, target) and the energy of the trip that led into each stay (`common.model.commute.draw_day`).

Two programs, both written per EV per simulation step with the SOC chain across stays explicit:

- **continuous** (`on_off=False`): power `p_ik ∈ [0, P]` while plugged, per stay
  `E_dep = E_arr + Δt·Σ_k p_ik ≤ capacity`, `E_dep ≥ target` at every departure inside the horizon,
  and the chain `E_arr(next) = E_dep(prev) − trip` (the simulator clips an arrival at 0: a slack
  with a large penalty models that clip where it can bind). Case pv: LP `max Σ_t min(PV_t, P_t)`
  with HiGHS; cases load/ramp: QP `min Σ_t (P_ref_t − P_t)²` with Clarabel. Every policy the
  simulator can run is feasible here, so its objective **bounds** every policy's reward.
- **on/off** (`on_off=True`): `x_ik ∈ {0, 1}` (the EV charges at P for the whole step). Energies
  are counted in whole steps, with needs rounded up as the state builder does
  (`common.control.state.whole_steps_min`). Per EV the cumulative number of charged steps `Y_j` at each
  departure has integer bounds: the stay's target rounded up, room to 100% rounded down — except
  a stay whose target is 100% (every home stay), which is pinned to exactly the steps to full
  (its last step is the partial one the simulator gives: an EV takes only what fits) and resets
  the chain to full. The objective is the exact piecewise-linear form through the integer points
  of `(P_ref − P·n)²` resp. `min(PV, P·n)` in the fleet count `n`, as unit segments. The matrix
  (stay rows, count rows) is a network matrix with integral bounds, so the LP's basic optimum is
  integral: it is solved as an LP (HiGHS dual simplex) and integrality is checked, not imposed.
  `hold_control_step=True` adds `n_t = n_{t+1}` over the two steps of each control step (the
  simulator holds an action for a control step); that breaks the network structure, so that
  variant is a MILP.

**The on/off bound and its replay.** `objective` is the on/off program's optimum, the bound of an
on/off fleet (`objective_bound` and `mip_gap` say how far from proved it is: 0 for the network LP,
whose basic optimum is integral; HiGHS's own gap for a MILP); `model_fleet_kw` and
`model_reward_per_day` are that program's own fleet power (P·n) and reward per day. The model counts
the partial last step of a charge to 100% as a full step of P. Its schedule executed per EV with the
simulator's physics (an EV takes only what fits) gives `fleet_kw` and the reported `reward`: on those
partial steps the fleet draws less than planned, with no EV put on to make it up, so the replayed
schedule tracks worse than the bound, and worse than policies that see the real draw (MPC, FQI). The
replay is one more row of an evaluation, not a yardstick (`common.yardstick.run`). The bound is of
the whole-step model, a fleet whose EVs draw P at every step they are on. A simulated fleet's EVs
also draw the part-step that fills a battery (and may fill one at work, which the program's
whole-step stays do not allow): those levels lie outside the program, so against a simulated fleet
the bound is checked, not proved. On a small fleet they matter: with 8 EVs on the load case, greedy,
MPC and the replay itself exceed it (tests/yardstick/test_evaluation.py); on the 100-EV evaluations
of docs/results none does.

Targets are hard wherever they are physically reachable; where a target is out of reach even
charging at full power at every plugged step since the horizon start (of that program's kind:
continuous or whole steps), the target is lowered to the reachable maximum — the soft target with
an infinite penalty: the miss is as small as physics allows — and the miss is reported.

Mixed fleets (`fleet.chargers`, docs/design.md §9.3): each EV has its own max power, and a
modulating station's EV is treated continuously (power in [0, max], its minimum relaxed) while an
on/off one stays on/off. The continuous program takes each EV's max as its bound. The on/off
program of a fleet that is not the paper's homogeneous on/off one is a MILP (`_solve_mixed`): the
same whole-step stays per EV in its own step energy (fractional for a modulating EV), the fleet's
kW the sum of the EVs', and the reward's exact piecewise-linear form through the integer kW
(tracking) or `min(PV, P)` (PV) as the objective; HiGHS branch and bound within `time_limit`.

`OraclePolicy` replays a solution's fleet count per control step inside `common.sim.simulator`, so
its figures come from the same code as every other policy's.

API: `solve_oracle(config, case, days, *, on_off=False, hold_control_step=False) -> OracleSolution`,
`build_horizon(config, case, days) -> Horizon`, `OraclePolicy(solution, mode="first")`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from common.control.policy import Decision, Policy
from common.model.commute import draw_day
from common.model.config import Case, Config, ConfigError
from common.model.fleet import ENERGY_EPS_KWH, HOME, WORK, Fleet
from common.model.rewards import reference_kw, reward

# Rounding tolerance of a need in whole steps (the state builder's `_STEP_TOL`).
_STEP_TOL = 1e-6
# Penalty per kWh of "free" energy at an arrival clipped at 0 SOC (only where that clip can bind).
_CLIP_PENALTY = {Case.pv: 1e3, Case.load: 1e6, Case.ramp: 1e6}
# Integrality tolerance of the on/off LP's solution.
INTEGRALITY_TOL = 1e-6


class OracleError(RuntimeError):
    """The solver failed (not optimal) on an oracle program."""


@dataclass(frozen=True)
class Horizon:
    """The simulator's truth over a horizon of `days`, per EV stay.

    Stays are ordered by EV, then time. A stay covers simulation steps [start, end); `end` is the
    departure step, or `n_steps` when the EV is still plugged at the horizon's end (then it has no
    deadline inside the horizon: `deadline` is False and its target is not enforced).
    """

    config: Config
    case: Case
    days: int
    n_evs: int
    n_steps: int
    step_min: int
    dt_h: float
    capacity_kwh: float
    power_kw: float
    signal_kw: np.ndarray  # (n_steps,) PV or reference
    initial_kwh: np.ndarray  # (n_evs,) energy in the battery at the epoch
    stay_ev: np.ndarray
    stay_start: np.ndarray
    stay_end: np.ndarray
    stay_deadline: np.ndarray  # bool
    stay_target_kwh: np.ndarray  # energy asked for at departure
    stay_trip_kwh: np.ndarray  # energy of the trip that led into the stay (0 for an EV's first stay)
    stay_first: np.ndarray  # bool: the EV's first stay (plugged at the epoch)
    ev_max_kw: np.ndarray | None = None  # (n_evs,) each EV's station; None: `power_kw` for all
    ev_modulating: np.ndarray | None = None  # (n_evs,) bool; None: all on/off

    @property
    def n_stays(self) -> int:
        return int(self.stay_ev.size)

    @property
    def step_kwh(self) -> float:
        return self.power_kw * self.dt_h

    @property
    def max_kw(self) -> np.ndarray:
        return self.ev_max_kw if self.ev_max_kw is not None else np.full(self.n_evs, self.power_kw)

    @property
    def modulating(self) -> np.ndarray:
        return self.ev_modulating if self.ev_modulating is not None else np.zeros(self.n_evs, dtype=bool)

    @property
    def homogeneous(self) -> bool:
        """The paper's fleet: every EV on/off at `power_kw` (the network LP applies)."""
        return bool(np.all(self.max_kw == self.power_kw) and not self.modulating.any())

    @property
    def stay_len(self) -> np.ndarray:
        return self.stay_end - self.stay_start

    @property
    def pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(stay, ev, step) of every plugged EV-step, grouped by stay in order."""
        lens = self.stay_len
        stay = np.repeat(np.arange(self.n_stays), lens)
        offsets = np.concatenate(([0], np.cumsum(lens)[:-1]))
        k = self.stay_start[stay] + (np.arange(stay.size) - offsets[stay])
        return stay, self.stay_ev[stay], k


def build_horizon(config: Config, case: Case, days: int) -> Horizon:
    """Run `Fleet(config)` over `days` without charging and collect its stays and signals."""
    if days < 1:
        raise ValueError("days must be at least 1")
    case = Case(case)
    fleet = Fleet(config)
    n, spd, step = fleet.n, config.time.steps_per_day, config.time.sim_step_min
    n_steps = days * spd
    calendar = config.time.calendar()
    short = [d for d in range(days) if calendar.steps_in_day(d) != spd]
    if short:  # per-day figures below are reshapes of whole 24-hour days
        raise ConfigError(f"the oracle needs 24-hour days, and local day {short[0]} of this horizon has "
                          f"{calendar.day_minutes(short[0]) // 60} hours (a daylight-saving switch): choose an "
                          "epoch or a number of days that crosses none")
    plugged = np.zeros((n, n_steps), dtype=bool)
    location = np.zeros((n, n_steps), dtype=np.int8)
    target = np.zeros((n, n_steps))
    departure = np.zeros((n, n_steps), dtype=np.int64)
    initial = fleet.soc * fleet.capacity
    for k in range(n_steps):  # the simulator's order: events due at step k, then the step
        fleet.advance_events()
        plugged[:, k] = fleet.plugged
        location[:, k] = fleet.location
        target[:, k] = fleet.target
        departure[:, k] = fleet.departure
        fleet.tick()

    before = np.zeros_like(plugged)
    before[:, 1:] = plugged[:, :-1]
    after = np.zeros_like(plugged)
    after[:, :-1] = plugged[:, 1:]
    ev, start = np.nonzero(plugged & ~before)  # row-major: by EV, then time
    ev_end, last = np.nonzero(plugged & ~after)
    assert np.array_equal(ev, ev_end)
    end = last + 1
    first = np.ones(ev.size, dtype=bool)
    first[1:] = ev[1:] != ev[:-1]
    if np.any(start[first] != 0):
        raise ValueError("every EV must be plugged in at the epoch (it starts at home)")
    deadline = end < n_steps
    declared = departure[ev, start]
    if not (config.commute.declared_error_mean_h or config.commute.declared_error_sd_h) and np.any(
            declared[deadline] != end[deadline] * step):
        raise AssertionError("a stay's declared departure differs from when the EV left")
    # A driver who leaves before the declared departure has no target (no policy guarantees one; docs/design.md
    # §9.6): the oracle knows the real departure, and the bound stays a bound.
    early = deadline & (end * step < declared)

    schedules = [draw_day(config, fleet.params, d) for d in range(days)]
    trip = np.zeros(ev.size)
    for s in np.flatnonzero(~first):
        i, k = ev[s], start[s]
        sched = schedules[k // spd]
        loc = location[i, k]
        trip[s] = sched.to_work_kwh[i] if loc == WORK else sched.to_home_kwh[i]
        assert loc in (HOME, WORK)

    if case is Case.pv:
        from common.model.pv import make_pv_source

        source = make_pv_source(config)
        signal = np.concatenate([source.day(d).kw for d in range(days)])
    else:
        signal = np.tile(reference_kw(config, case, fleet.params.expected_daily_kwh), days)
    return Horizon(
        config=config, case=case, days=days, n_evs=n, n_steps=n_steps, step_min=step,
        dt_h=step / 60.0, capacity_kwh=fleet.capacity, power_kw=fleet.power,
        signal_kw=np.asarray(signal, dtype=np.float64), initial_kwh=initial,
        stay_ev=ev, stay_start=start, stay_end=end, stay_deadline=deadline,
        stay_target_kwh=np.where(early, 0.0, target[ev, start] * fleet.capacity), stay_trip_kwh=trip, stay_first=first,
        ev_max_kw=fleet.max_power_kw.copy(), ev_modulating=fleet.modulating.copy(),
    )


@dataclass(frozen=True)
class Miss:
    """A target out of physical reach: the EV leaves `shortfall_kwh` below it at `departure_step`."""

    ev: int
    arrival_step: int
    departure_step: int
    shortfall_kwh: float


@dataclass
class OracleSolution:
    """An oracle schedule and its figures.

    `fleet_kw` is the fleet power per simulation step as the simulator would measure it (for
    on/off: the schedule executed per EV, an EV taking only what fits); `reward_per_day` sums the
    simulator's per-step reward over each day, `reward` over the horizon. `objective` is the
    solver's objective in reward units (for the continuous program: the bound on any policy; for
    on/off: the whole-step model's value, which counts a partial last step as a full one).
    `n_on` is the number of EVs charging per step (on/off; for the continuous program the number
    with power > 0). `power_kw` is the per-EV power, sparse (n_evs × n_steps).
    """

    case: Case
    days: int
    on_off: bool
    hold_control_step: bool
    fleet_kw: np.ndarray
    signal_kw: np.ndarray
    power_kw: sp.csr_matrix
    n_on: np.ndarray
    objective: float
    reward_per_day: np.ndarray
    misses: list[Miss]
    solve_seconds: float
    build_seconds: float
    status: str
    steps_per_control: int
    step_min: int
    max_fractionality: float = 0.0  # on/off: largest distance of an x from {0, 1}
    pv_utilisation_per_day: np.ndarray | None = field(default=None)
    objective_bound: float | None = None  # on/off: the best `objective` possible (reward units; the LP's: itself)
    mip_gap: float | None = None  # on/off: |objective_bound − objective| / |objective| (0: proved optimal)
    model_fleet_kw: np.ndarray | None = None  # on/off: the program's own fleet power per step (P·n), kW
    # on/off: the program's own reward per day, from `model_fleet_kw` (sums to `objective`; a mixed fleet's tracking
    # objective is the square's piecewise-linear form through the integer kW, within 0.25 kW² a step of it)
    model_reward_per_day: np.ndarray | None = None
    model_pv_utilisation_per_day: np.ndarray | None = None  # on/off, case pv: the program's own per day

    @property
    def reward(self) -> float:
        return float(self.reward_per_day.sum())

    @property
    def pv_utilisation(self) -> float | None:
        """Σ min(PV, P) / Σ PV over the horizon (case pv)."""
        if self.case is not Case.pv:
            return None
        total = float(self.signal_kw.sum())
        return float(np.minimum(self.signal_kw, self.fleet_kw).sum() / total) if total > 0 else None

    def replay_loss(self, from_step: int = 0) -> dict | None:
        """On/off: why the schedule replayed with the simulator's physics falls short of the program's optimum,
        from simulation step `from_step` on: the steps where the EVs draw less than the model's P·n (the partial
        last step of a charge to full, counted as a full step in the model), the energy short, and the reward
        of the model and of the replay in all and on those steps alone."""
        if self.model_fleet_kw is None:
            return None
        model, real, signal = (a[from_step:] for a in (self.model_fleet_kw, self.fleet_kw, self.signal_kw))
        short = model - real > 1e-9
        dt_h = self.step_min / 60.0
        r_model, r_real = reward(self.case, model, signal), reward(self.case, real, signal)
        return {"steps": int(model.size), "short_steps": int(short.sum()),
                "kwh_short": float((model - real)[short].sum() * dt_h),
                "model_reward": float(r_model.sum()), "replay_reward": float(r_real.sum()),
                "model_reward_short_steps": float(r_model[short].sum()),
                "replay_reward_short_steps": float(r_real[short].sum())}

    def control_counts(self, mode: str = "first") -> np.ndarray:
        """The fleet count per control step: the first step's `n` ("first"), the rounded mean ("mean")
        or the max ("max") over the control step's simulation steps."""
        n = self.n_on.reshape(-1, self.steps_per_control)
        if mode == "first":
            return n[:, 0].copy()
        if mode == "mean":
            return np.floor(n.mean(axis=1) + 0.5).astype(np.int64)
        if mode == "max":
            return n.max(axis=1)
        raise ValueError(f"unknown replay mode {mode!r}; choose first, mean or max")


# -- reach: the most each stay can get ------------------------------------------------------------


def _continuous_reach(h: Horizon) -> np.ndarray:
    """Most energy at each stay's departure, charging at its max power at every plugged step (SOC chain)."""
    reach = np.zeros(h.n_stays)
    step_kwh = h.max_kw[h.stay_ev] * h.dt_h
    for s in range(h.n_stays):
        arr = h.initial_kwh[h.stay_ev[s]] if h.stay_first[s] else max(0.0, reach[s - 1] - h.stay_trip_kwh[s])
        reach[s] = min(h.capacity_kwh, arr + step_kwh[s] * h.stay_len[s])
    return reach


def _continuous_targets(h: Horizon) -> tuple[np.ndarray, list[Miss]]:
    """Hard targets (kWh at departure): the asked-for ones, lowered to the reach where out of it."""
    reach = _continuous_reach(h)
    want = np.where(h.stay_deadline, h.stay_target_kwh, 0.0)
    out = (want - reach > ENERGY_EPS_KWH) & h.stay_deadline
    misses = [Miss(int(h.stay_ev[s]), int(h.stay_start[s]), int(h.stay_end[s]), float(want[s] - reach[s]))
              for s in np.flatnonzero(out)]
    return np.where(out, reach, want), misses


def _step_bounds(h: Horizon) -> tuple[np.ndarray, np.ndarray, list[Miss]]:
    """Bounds [lo, hi] on the cumulative charged steps Y at each stay's departure, in steps of the EV's own
    step energy q (its max power × δs): whole steps for an on/off EV, any fraction for a modulating one.

    Per EV, energy since the last full charge is `E_base − trips + q·(Y − Y_base)`; a stay whose
    target is 100% (or whose target cannot be met in whole steps without filling up) is pinned to
    the steps to full and resets the chain to full. Targets out of reach are lowered to the reach.
    """
    cap = h.capacity_kwh
    q_ev = h.max_kw * h.dt_h
    whole_ev = ~h.modulating
    lo = np.zeros(h.n_stays)
    hi = np.zeros(h.n_stays)
    misses: list[Miss] = []
    base, e_base, trips, y_reach = 0.0, 0.0, 0.0, 0.0
    for s in range(h.n_stays):
        q, whole = float(q_ev[h.stay_ev[s]]), bool(whole_ev[h.stay_ev[s]])
        up_to = (lambda x: math.ceil(x - _STEP_TOL)) if whole else (lambda x: x)
        down_to = (lambda x: math.floor(x + _STEP_TOL)) if whole else (lambda x: x)
        if h.stay_first[s]:
            base, e_base, trips, y_reach = 0.0, float(h.initial_kwh[h.stay_ev[s]]), 0.0, 0.0
        else:
            trips += float(h.stay_trip_kwh[s])
        level = e_base - trips  # energy here if nothing was charged since the base
        room = cap - level
        up = max(0, up_to(room / q))  # steps to full (the last one partial)
        down = max(0, down_to(room / q))  # whole steps that fit
        y_reach = min(y_reach + int(h.stay_len[s]), base + up)  # charging at every plugged step
        if not h.stay_deadline[s]:
            lo[s], hi[s] = 0, base + up  # no departure inside the horizon: anything up to full
            continue
        need = max(0, up_to((h.stay_target_kwh[s] - level) / q))
        full = h.stay_target_kwh[s] >= cap - ENERGY_EPS_KWH or need > down  # then need == up
        lo[s], hi[s] = base + need, base + (up if full else down)
        if lo[s] > y_reach + 1e-9:
            got = min(cap, level + q * (y_reach - base))
            misses.append(Miss(int(h.stay_ev[s]), int(h.stay_start[s]), int(h.stay_end[s]),
                               float(h.stay_target_kwh[s] - got)))
            lo[s] = y_reach  # leaves below target, not full: the chain carries on from the same base
            continue
        y_reach = min(y_reach, hi[s])
        if full:
            base, e_base, trips, y_reach = hi[s], cap, 0.0, hi[s]
    return lo, hi, misses


# -- helpers --------------------------------------------------------------------------------------


def _limit_kw(h: Horizon) -> float | None:
    """The site's power limit (`site.max_kw`): every program bounds the fleet's power per step by it."""
    return h.config.site.max_kw


def _infeasible(h: Horizon, solver: str, message: str) -> OracleError:
    limit = _limit_kw(h)
    if limit is None:
        return OracleError(f"{solver}: {message}")
    return OracleError(f"{solver}: {message} (site.max_kw {limit:g} kW: the targets may not fit under the limit)")


def _coo(rows: list[np.ndarray], cols: list[np.ndarray], vals: list[np.ndarray], shape) -> sp.csc_matrix:
    return sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=shape)


def _per_day(h: Horizon, values: np.ndarray) -> np.ndarray:
    """Per local day (a replay's horizon keeps the calendar's 23- and 25-hour days; a commute's has 24-hour ones)."""
    cal = h.config.time.calendar()
    return np.add.reduceat(values, [cal.day_start_step(d) for d in range(h.days)])


def _pv_utilisation(h: Horizon, fleet_kw: np.ndarray) -> np.ndarray | None:
    if h.case is not Case.pv:
        return None
    pv_day = _per_day(h, h.signal_kw)
    used = _per_day(h, np.minimum(h.signal_kw, fleet_kw))
    return np.divide(used, pv_day, out=np.full(h.days, np.nan), where=pv_day > 0)


def _mip_gap(objective: float, bound: float | None) -> float | None:
    if bound is None or not np.isfinite(bound):
        return None
    return max(0.0, abs(bound - objective)) / max(abs(objective), 1e-9)


def _finish(h: Horizon, *, on_off: bool, hold: bool, power: sp.csr_matrix, n_on: np.ndarray, objective: float,
            misses: list[Miss], solve_s: float, build_s: float, status: str, frac: float = 0.0,
            model_kw: np.ndarray | None = None, bound: float | None = None) -> OracleSolution:
    """The solution's figures: the schedule executed (`fleet_kw`, `reward_per_day`) and, for on/off, the
    program's own (`model_kw`: its fleet power per step; `bound`: the best objective possible)."""
    fleet_kw = np.asarray(power.sum(axis=0)).ravel()
    r = reward(h.case, fleet_kw, h.signal_kw)
    util = _pv_utilisation(h, fleet_kw)
    model: dict = {}
    if model_kw is not None:
        model = dict(model_fleet_kw=model_kw, model_reward_per_day=_per_day(h, reward(h.case, model_kw, h.signal_kw)),
                     model_pv_utilisation_per_day=_pv_utilisation(h, model_kw), objective_bound=bound,
                     mip_gap=_mip_gap(objective, bound))
    return OracleSolution(
        case=h.case, days=h.days, on_off=on_off, hold_control_step=hold, fleet_kw=fleet_kw,
        signal_kw=h.signal_kw, power_kw=power, n_on=n_on, objective=objective, reward_per_day=_per_day(h, r),
        misses=misses, solve_seconds=solve_s, build_seconds=build_s, status=status,
        steps_per_control=h.config.time.steps_per_control, step_min=h.step_min, max_fractionality=frac,
        pv_utilisation_per_day=util, **model,
    )


# -- continuous program ---------------------------------------------------------------------------


def _solve_continuous(h: Horizon, t0: float) -> OracleSolution:
    """Variables [p (pairs), E_arr (n_s), E_dep (n_s), clip slack (n_c), y (n_k)]; y is P_t (pv: min(PV, P_t))
    or P_t − P_ref_t (tracking)."""
    pair_stay, pair_ev, pair_k = h.pairs
    m, n_s, n_k = pair_stay.size, h.n_stays, h.n_steps
    tgt, misses = _continuous_targets(h)
    prev = np.arange(n_s) - 1
    # The arrival clip at 0 can bind only where the previous departure may be below the trip.
    clip = np.flatnonzero(~h.stay_first & (h.stay_trip_kwh > np.where(h.stay_first, 0.0, np.roll(tgt, 1))))
    n_c = clip.size
    o_arr, o_dep, o_clip, o_y = m, m + n_s, m + 2 * n_s, m + 2 * n_s + n_c
    nv = o_y + n_k
    ar = np.arange
    # equalities: stay energy (n_s), chain (n_s), fleet (n_k)
    eq_rows = [pair_stay, ar(n_s), ar(n_s),
               n_s + ar(n_s), n_s + np.flatnonzero(~h.stay_first), n_s + clip,
               2 * n_s + pair_k, 2 * n_s + ar(n_k)]
    eq_cols = [ar(m), o_dep + ar(n_s), o_arr + ar(n_s),
               o_arr + ar(n_s), o_dep + prev[~h.stay_first], o_clip + ar(n_c),
               ar(m), o_y + ar(n_k)]
    eq_vals = [np.full(m, -h.dt_h), np.ones(n_s), -np.ones(n_s),
               np.ones(n_s), -np.ones(int((~h.stay_first).sum())), -np.ones(n_c),
               -np.ones(m), np.ones(n_k)]
    b_eq = np.concatenate([np.zeros(n_s), np.where(h.stay_first, h.initial_kwh[h.stay_ev], -h.stay_trip_kwh),
                           np.zeros(n_k)])
    lb = np.zeros(nv)
    ub = np.full(nv, np.inf)
    ub[:m] = h.max_kw[pair_ev]
    lb[o_dep : o_dep + n_s] = tgt
    ub[o_dep : o_dep + n_s] = h.capacity_kwh
    cost = np.zeros(nv)
    cost[o_clip : o_clip + n_c] = _CLIP_PENALTY[h.case]

    if h.case is Case.pv:
        # y_t = u_t ≤ PV_t and u_t ≤ Σ p: the fleet row becomes an inequality u − Σ p ≤ 0.
        from scipy.optimize import linprog

        n_eq = 2 * n_s
        a_eq = _coo(eq_rows[:6], eq_cols[:6], eq_vals[:6], (n_eq, nv))
        a_ub = _coo([eq_rows[6] - 2 * n_s, eq_rows[7] - 2 * n_s], eq_cols[6:], eq_vals[6:], (n_k, nv))
        b_ub = np.zeros(n_k)
        if (limit := _limit_kw(h)) is not None:  # Σ_i p_ik ≤ the site limit, every step
            a_ub = sp.vstack([a_ub, sp.csc_matrix((np.ones(m), (pair_k, ar(m))), shape=(n_k, nv))]).tocsc()
            b_ub = np.concatenate([b_ub, np.full(n_k, limit)])
        ub[o_y:] = h.signal_kw
        cost[o_y:] = -1.0
        build_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        res = linprog(cost, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=b_eq[:n_eq],
                      bounds=np.column_stack([lb, ub]), method="highs")
        solve_s = time.perf_counter() - t1
        if res.status != 0:
            raise _infeasible(h, "HiGHS", res.message)
        x = res.x
        objective = float(x[o_y:].sum())
        status = "optimal"
    else:
        import clarabel

        b_eq[2 * n_s :] = -h.signal_kw  # y − Σ p = −P_ref
        if (limit := _limit_kw(h)) is not None:  # y = P_t − P_ref_t, and P_t ≤ the site limit
            ub[o_y:] = limit - h.signal_kw
        a_eq = _coo(eq_rows, eq_cols, eq_vals, (2 * n_s + n_k, nv))
        # Inequalities from the finite bounds: x ≤ ub and −x ≤ −lb.
        up = np.flatnonzero(np.isfinite(ub))
        low = np.flatnonzero(np.isfinite(lb) & (np.arange(nv) < o_y))
        a_in = sp.vstack([sp.csc_matrix((np.ones(up.size), (ar(up.size), up)), shape=(up.size, nv)),
                          sp.csc_matrix((-np.ones(low.size), (ar(low.size), low)), shape=(low.size, nv))])
        a = sp.vstack([a_eq, a_in]).tocsc()
        b = np.concatenate([b_eq, ub[up], -lb[low]])
        p_mat = sp.csc_matrix((np.full(n_k, 2.0), (o_y + ar(n_k), o_y + ar(n_k))), shape=(nv, nv))
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        cones = [clarabel.ZeroConeT(a_eq.shape[0]), clarabel.NonnegativeConeT(up.size + low.size)]
        build_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        sol = clarabel.DefaultSolver(p_mat, cost, a, b, cones, settings).solve()
        solve_s = time.perf_counter() - t1
        status = str(sol.status)
        if status not in ("Solved", "AlmostSolved"):
            raise _infeasible(h, "Clarabel", status)
        x = np.asarray(sol.x)
        objective = -float(np.square(x[o_y:]).sum())
    p = np.clip(x[:m], 0.0, h.max_kw[pair_ev])
    p[p < 1e-9] = 0.0
    power = sp.csr_matrix((p, (pair_ev, pair_k)), shape=(h.n_evs, n_k))
    n_on = np.bincount(pair_k[p > 1e-6], minlength=n_k)
    return _finish(h, on_off=False, hold=False, power=power, n_on=n_on, objective=objective, misses=misses,
                   solve_s=solve_s, build_s=build_s, status=status)


# -- on/off program -------------------------------------------------------------------------------


def _segments(h: Horizon, cap_k: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit segments of the fleet count per step: (step, upper bound, cost per unit) to minimise.

    Tracking: segment m of step t is the m-th EV on, cost (r − P(m+1))² − (r − Pm)², increasing in m.
    PV: gain P for each of ⌊PV/P⌋ EVs, PV mod P for one more, nothing above (as negative costs).
    """
    p_kw, r = h.power_kw, h.signal_kw
    limit = _limit_kw(h)
    most = None if limit is None else math.floor(limit / p_kw + 1e-9)  # EVs at P the site limit allows
    if most is not None:
        cap_k = np.minimum(cap_k, most)
    if h.case is Case.pv:
        full = np.floor(r / p_kw + 1e-12)
        steps = np.repeat(np.arange(h.n_steps), 3)
        ub = np.column_stack([full, np.ones(h.n_steps), np.full(h.n_steps, np.inf)])
        if most is not None:
            # The segments fill in order (their gains fall), so capping them in order caps the count exactly.
            first = np.minimum(ub[:, 0], most)
            second = np.minimum(ub[:, 1], most - first)
            ub = np.column_stack([first, second, most - first - second])
        ub = ub.ravel()
        gain = np.column_stack([np.full(h.n_steps, p_kw), r - p_kw * full, np.zeros(h.n_steps)]).ravel()
        return steps, ub, -gain
    steps = np.repeat(np.arange(h.n_steps), cap_k)
    offsets = np.concatenate(([0], np.cumsum(cap_k)[:-1]))
    mm = np.arange(steps.size) - offsets[steps]
    cost = np.square(r[steps] - p_kw * (mm + 1)) - np.square(r[steps] - p_kw * mm)
    return steps, np.ones(steps.size), cost


def _execute_on_off(h: Horizon, pair_stay, pair_ev, pair_k, on: np.ndarray) -> sp.csr_matrix:
    """Per-EV power of a schedule under the simulator's physics (an EV takes only what fits). `on` is the
    share of each pair's step energy: 0 or 1 for an on/off EV, any fraction for a modulating one."""
    cap = h.capacity_kwh
    q_ev = h.max_kw * h.dt_h
    share = np.asarray(on, dtype=np.float64)
    power = np.zeros(pair_stay.size)
    energy = 0.0
    for s in range(h.n_stays):
        q = q_ev[h.stay_ev[s]]
        lo, hi = np.searchsorted(pair_stay, [s, s + 1])
        energy = h.initial_kwh[h.stay_ev[s]] if h.stay_first[s] else max(0.0, energy - h.stay_trip_kwh[s])
        for j in np.flatnonzero(share[lo:hi] > 0) + lo:
            e = min(q if share[j] == 1.0 else q * share[j], cap - energy)
            if e < ENERGY_EPS_KWH:
                continue
            energy = min(cap, energy + e)
            power[j] = e / h.dt_h
    return sp.csr_matrix((power, (pair_ev, pair_k)), shape=(h.n_evs, h.n_steps))


def _solve_on_off(h: Horizon, hold: bool, t0: float, time_limit: float) -> OracleSolution:
    """Variables [x (pairs), Y (n_s), w (segments)]; rows: Y_j − Y_prev − Σ x = 0 per stay,
    Σ w − Σ x = 0 per step (network), and n_t − n_{t+1} = 0 per control step when holding."""
    from scipy.optimize import LinearConstraint, milp

    if not h.homogeneous:
        if hold:
            raise ValueError("hold_control_step applies to the paper's homogeneous on/off fleet")
        return _solve_mixed(h, t0, time_limit)
    pair_stay, _pair_ev, pair_k = h.pairs
    m, n_s, n_k = pair_stay.size, h.n_stays, h.n_steps
    lo, hi, misses = _step_bounds(h)
    cap_k = np.bincount(pair_k, minlength=n_k)
    seg_k, seg_ub, seg_cost = _segments(h, cap_k)
    n_w = seg_k.size
    o_y, o_w = m, m + n_s
    nv = o_w + n_w
    ar = np.arange
    nf = ~h.stay_first
    rows = [pair_stay, ar(n_s), np.flatnonzero(nf), n_s + pair_k, n_s + seg_k]
    cols = [ar(m), o_y + ar(n_s), o_y + ar(n_s)[nf] - 1, ar(m), o_w + ar(n_w)]
    vals = [-np.ones(m), np.ones(n_s), -np.ones(int(nf.sum())), -np.ones(m), np.ones(n_w)]
    n_rows = n_s + n_k
    if hold:
        spc = h.config.time.steps_per_control
        pos = pair_k % spc
        ctrl = pair_k // spc
        sel = pos < spc - 1  # n at position j minus n at position j+1 of the same control step
        row_a = n_rows + ctrl * (spc - 1) + pos
        rows += [row_a[sel], (n_rows + ctrl * (spc - 1) + pos - 1)[pos > 0]]
        cols += [ar(m)[sel], ar(m)[pos > 0]]
        vals += [np.ones(int(sel.sum())), -np.ones(int((pos > 0).sum()))]
        n_rows += (n_k // spc) * (spc - 1)
    a = _coo(rows, cols, vals, (n_rows, nv))
    cost = np.concatenate([np.zeros(m + n_s), seg_cost])
    lb = np.concatenate([np.zeros(m), lo, np.zeros(n_w)])
    ub = np.concatenate([np.ones(m), hi, seg_ub])
    const = float(np.square(h.signal_kw).sum()) if h.case is not Case.pv else 0.0
    build_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    if hold:
        integrality = np.concatenate([np.ones(m), np.zeros(n_s + n_w)])
        res = milp(cost, integrality=integrality, bounds=(lb, ub),
                   constraints=LinearConstraint(a, np.zeros(n_rows), np.zeros(n_rows)),
                   options={"time_limit": time_limit, "mip_rel_gap": 1e-6})
        ok = res.status == 0 or (res.status == 1 and res.x is not None)
        status = "optimal" if res.status == 0 else f"time limit ({res.message})"
        dual = getattr(res, "mip_dual_bound", None)
    else:
        from scipy.optimize import linprog

        res = linprog(cost, A_eq=a, b_eq=np.zeros(n_rows), bounds=np.column_stack([lb, ub]), method="highs-ds")
        ok = res.status == 0
        status = "optimal"
        dual = res.fun if ok else None  # the LP's optimum bounds its integer points; integral: it is one
    solve_s = time.perf_counter() - t1
    if not ok:
        raise _infeasible(h, "HiGHS", res.message)
    x = res.x[:m]
    frac = float(np.max(np.minimum(x, 1.0 - x), initial=0.0))
    on = x > 0.5
    power = _execute_on_off(h, pair_stay, _pair_ev, pair_k, on)
    n_on = np.bincount(pair_k[on], minlength=n_k)
    model_kw = h.power_kw * n_on.astype(np.float64)
    # reward units: −Σ (P_ref − P n)², or Σ min(PV, P n); a fractional LP point (never seen) is valued as rounded
    objective = -(float(res.fun) + const) if frac <= INTEGRALITY_TOL else float(reward(h.case, model_kw,
                                                                                        h.signal_kw).sum())
    bound = None if dual is None or not np.isfinite(dual) else -(float(dual) + const)
    return _finish(h, on_off=True, hold=hold, power=power, n_on=n_on, objective=objective, misses=misses,
                   solve_s=solve_s, build_s=build_s, status=status, frac=frac, model_kw=model_kw, bound=bound)


def _solve_mixed(h: Horizon, t0: float, time_limit: float) -> OracleSolution:
    """The on/off program of a mixed fleet: variables [x (pairs), Y (n_s), fleet kW per step, objective].

    x is the share of a step an EV charges at its max (integral for on/off EVs); `P_t = Σ max_i x_it`.
    Tracking: P_t is the sum of unit kW segments of increasing cost `(r − (m+1))² − (r − m)²` — the exact
    piecewise-linear form through the integer kW, within 0.25 kW² a step of the square. PV: u_t ≤ PV_t,
    u_t ≤ P_t, maximise Σ u_t.
    """
    from scipy.optimize import LinearConstraint, milp

    pair_stay, pair_ev, pair_k = h.pairs
    m, n_s, n_k = pair_stay.size, h.n_stays, h.n_steps
    lo, hi, misses = _step_bounds(h)
    kw = h.max_kw[pair_ev]
    cap_k = np.bincount(pair_k, weights=kw, minlength=n_k)  # the most the plugged EVs draw per step
    limit = _limit_kw(h)
    if limit is not None:
        cap_k = np.minimum(cap_k, limit)
    ar = np.arange
    nf = ~h.stay_first
    o_y = m
    rows = [pair_stay, ar(n_s), np.flatnonzero(nf)]
    cols = [ar(m), o_y + ar(n_s), o_y + ar(n_s)[nf] - 1]
    vals = [-np.ones(m), np.ones(n_s), -np.ones(int(nf.sum()))]
    r = h.signal_kw
    if h.case is Case.pv:
        o_u = m + n_s
        nv = o_u + n_k
        # u_t − Σ kw x ≤ 0 (rows n_s …), as the last block of rows with an upper bound of 0
        rows += [n_s + pair_k, n_s + ar(n_k)]
        cols += [ar(m), o_u + ar(n_k)]
        vals += [-kw, np.ones(n_k)]
        cost = np.zeros(nv)
        cost[o_u:] = -1.0
        lb = np.concatenate([np.zeros(m), lo, np.zeros(n_k)])
        ub = np.concatenate([np.ones(m), hi, r])
        row_lo = np.concatenate([np.zeros(n_s), np.full(n_k, -np.inf)])
        row_hi = np.zeros(n_s + n_k)
        const = 0.0
        if limit is not None:  # Σ kw x ≤ the site limit per step (rows n_s + n_k …)
            rows += [n_s + n_k + pair_k]
            cols += [ar(m)]
            vals += [kw]
            row_lo = np.concatenate([row_lo, np.full(n_k, -np.inf)])
            row_hi = np.concatenate([row_hi, np.full(n_k, limit)])
    else:
        seg_k = np.repeat(ar(n_k), np.ceil(cap_k).astype(np.int64))
        offsets = np.concatenate(([0], np.cumsum(np.ceil(cap_k).astype(np.int64))[:-1]))
        mm = ar(seg_k.size) - offsets[seg_k]
        o_w = m + n_s
        nv = o_w + seg_k.size
        rows += [n_s + pair_k, n_s + seg_k]  # Σ w − Σ kw x = 0 per step
        cols += [ar(m), o_w + ar(seg_k.size)]
        vals += [-kw, np.ones(seg_k.size)]
        cost = np.concatenate([np.zeros(m + n_s), np.square(r[seg_k] - (mm + 1)) - np.square(r[seg_k] - mm)])
        lb = np.concatenate([np.zeros(m), lo, np.zeros(seg_k.size)])
        # Unit kW segments up to the most the step allows; a limit that is not whole kW shortens its last one.
        seg_ub = np.ones(seg_k.size) if limit is None else np.minimum(1.0, cap_k[seg_k] - mm)
        ub = np.concatenate([np.ones(m), hi, seg_ub])
        row_lo = row_hi = np.zeros(n_s + n_k)
        const = float(np.square(r).sum())
    a = _coo(rows, cols, vals, (row_lo.size, nv))
    integrality = np.zeros(nv)
    integrality[:m] = ~h.modulating[pair_ev]
    build_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    res = milp(cost, integrality=integrality, bounds=(lb, ub), constraints=LinearConstraint(a, row_lo, row_hi),
               options={"time_limit": time_limit, "mip_rel_gap": 1e-4})
    solve_s = time.perf_counter() - t1
    if not (res.status == 0 or (res.status == 1 and res.x is not None)):
        raise _infeasible(h, "HiGHS", res.message)
    status = "optimal" if res.status == 0 else "time limit"
    bound = getattr(res, "mip_dual_bound", None)  # how good the optimum can be, for a schedule stopped early
    x = np.clip(res.x[:m], 0.0, 1.0)
    on_off = ~h.modulating[pair_ev]
    x = np.where(on_off, (x > 0.5).astype(np.float64), np.where(x < 1e-9, 0.0, x))
    frac = float(np.max(np.minimum(res.x[:m], 1.0 - res.x[:m])[on_off], initial=0.0))
    objective = -(float(res.fun) + const) if h.case is not Case.pv else -float(res.fun)
    power = _execute_on_off(h, pair_stay, pair_ev, pair_k, x)
    n_on = np.bincount(pair_k[x > 0], minlength=n_k)
    model_kw = np.bincount(pair_k, weights=kw * x, minlength=n_k)
    if bound is not None and np.isfinite(bound):
        bound = -(float(bound) + const) if h.case is not Case.pv else -float(bound)
    return _finish(h, on_off=True, hold=False, power=power, n_on=n_on, objective=objective, misses=misses,
                   solve_s=solve_s, build_s=build_s, status=status, frac=frac, model_kw=model_kw, bound=bound)


def solve_oracle(config: Config, case: Case | str | None, days: int, *, on_off: bool = False,
                 hold_control_step: bool = False, time_limit: float = 60.0,
                 horizon: Horizon | None = None) -> OracleSolution:
    """Solve `days` days (from the epoch) of `case` with perfect foresight.

    `on_off=False`: the continuous program (the bound on every policy). `on_off=True`: EVs at 0 or P
    per step (as the learned policy acts); with `hold_control_step=True` the fleet count is also
    held constant over each control step (a MILP, stopped after `time_limit` seconds with the
    best schedule found). `horizon` reuses a `build_horizon` result.
    """
    t0 = time.perf_counter()
    case = Case(case) if case is not None else config.case
    if hold_control_step and not on_off:
        raise ValueError("hold_control_step applies to the on/off program")
    h = horizon if horizon is not None else build_horizon(config, case, days)
    if h.case is not case or h.days != days:
        raise ValueError("the horizon given is for another case or length")
    return _solve_on_off(h, hold_control_step, t0, time_limit) if on_off else _solve_continuous(h, t0)


class OraclePolicy(Policy):
    """Replays an oracle solution's fleet count per control step, clipped into [n_min, n_max].

    The simulator dispatches the least-laxity EVs, not the oracle's own, so a per-EV schedule is not
    replayed exactly: only its count is. `mode` picks the count of a control step (see
    `OracleSolution.control_counts`); a solution with `hold_control_step=True` has one count per
    control step, so every mode agrees. Beyond the solution's horizon it acts like `latest`.
    """

    name = "oracle"

    def __init__(self, solution: OracleSolution, mode: str = "first") -> None:
        self.solution = solution
        self.counts = solution.control_counts(mode)
        self.control_min = solution.step_min * solution.steps_per_control

    def reset(self, config: Config, case: Case) -> None:
        if Case(case) is not self.solution.case:
            raise ValueError(f"the oracle solution is for case {self.solution.case.value}, not {Case(case).value}")

    def act(self, decision: Decision) -> int:
        c = decision.now_min // self.control_min
        want = int(self.counts[c]) if c < self.counts.size else decision.n_min
        return min(max(want, decision.n_min), decision.n_max)
