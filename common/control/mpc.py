"""`mpc`: what a practitioner would deploy instead of learning (ACN-Sim's adacharge style, docs/design.md §7.5).

Every control step it solves one program over the EVs plugged in now — their declared departures
and energy needs, no knowledge of future arrivals — against the signal known ahead: the purchased
reference (load, ramp: a QP, Clarabel) or a PV forecast (pv: an LP, HiGHS), over the rest of the
day by default. With a driver model (`mpc+drivers`) it plans with the departures the site believes
and for the stays it expects: each block's expected arrivals (`Decision.arrivals_kwh`, the driver
model's mean energy by hour of arrival) as one more EV that must take them. Without them the plan
spreads the plugged EVs' energy over a curve that later arrivals will fill. It then applies only
the first control step, as a count through the usual dispatch: the `a ∈ H_t` whose predicted fleet
power over the step scores best against the plan's (closest to it when tracking; covering its PV
use with the fewest EVs in the PV case).

**The program.** Per EV `i` and horizon block `b`, a power `p_ib ∈ [0, P_i · f_ib]` (`f_ib` the part
of the block before the EV leaves). Energy `Σ_b p_ib · len_b` is at most the EV's room to full and
at least its need for the stay's target — all of it when the EV leaves inside the horizon, otherwise
what it could not still get after the horizon at full power. Tracking: minimise
`Σ_b len_b · (ref_b − Σ_i p_ib)²`. PV: maximise `Σ_b len_b · min(F_b, Σ_i p_ib)` less a tiny cost per kWh,
so that the plan takes grid energy only where a target needs it; `F` is the latest PV sample over
the first control step (persistence, as greedy uses) and clear sky × the forecast class's mean
clear-sky index after it (`Decision.ahead_kw`): no knowledge of the real PV ahead.

**The envelope program** (`program="envelope"`, tracking cases, *our choice*): the same program on the fleet's
energy envelope, one power per block instead of one per EV and block. Per EV and span of blocks, what it can take
in the span (its room to full, or all it could take there at full power, whichever is less) and what it must
(its need less what it could take outside the span); summed over the EVs, the fleet's energy in each span from
the start and to the end must lie between the two sums, and its power in a block within the sum of the EVs' caps
there. Every schedule of the per-EV program is in it (a relaxation: the fleet may move energy between two EVs'
windows), and it has two dozen variables whatever the fleet: a decision at 10,000 EVs takes milliseconds instead
of seconds (benchmarks/bench_mpc.py). The PV case keeps the per-EV LP: when it takes grid energy for a target is
a tie there, which the envelope's vertex breaks differently (earlier), and the per-EV LP's is the measured one.

**Move blocking** (*our choice*): the first `fine_steps` simulation steps are blocks of their own;
after that, blocks of `coarse_min` minutes. The far future only has to be roughly right, and this
keeps the program small: 100 EVs over a whole day is about 2,600 variables instead of 14,400.
Decision time is what the paper argues against: learning looks the action up instead of solving
a program every period (benchmarks/bench_mpc.py measures both).
"""

from __future__ import annotations

import math
import time

import numpy as np
import scipy.sparse as sp

from common.control.policy import Decision, Policy
from common.model.config import MINUTES_PER_DAY, Case, Config
from common.model.rewards import reward

GRID_COST = 1e-4  # PV case: per kWh charged; small beside one kWh of PV used (weight 1), so it only breaks ties
EARLIER_PV = 0.999  # PV case: weight of PV used one step later relative to now (ties go to the sure PV of now)
PROGRAMS = ("per_ev", "envelope")
ENVELOPE_TOL_KWH = 1e-6  # the envelope's bounds a hair apart: float sums of the same energies are not infeasible


class MPCError(RuntimeError):
    """The solver failed on a control step's program."""


class MPC(Policy):
    """Receding-horizon optimisation over the plugged EVs; the first step applied as a count.

    Parameters
    ----------
    horizon_h: hours ahead the program plans; None: to the end of the day (at least one control step).
    fine_steps: simulation steps at full resolution at the start of the horizon.
    coarse_min: block length after them, minutes.
    arrivals: plan for the stays the site expects too, when the decision carries them (`Decision.arrivals_kwh`,
        from a driver model): each block's expected energy as one more EV, plugged from the next control step
        after it arrives until the horizon's end, which must take it all.
    arrival_h: the hours such an EV takes at least to charge (its power is its energy over them): a block's
        arrivals are several EVs, each at its station's power until its request is in.
    program: "per_ev" (a power per EV and block) or "envelope" (tracking cases: a power per block within the
        fleet's energy envelope, at a cost that does not grow with the fleet; the PV case keeps the per-EV LP).
    """

    name = "mpc"

    def __init__(self, horizon_h: float | None = None, fine_steps: int = 6, coarse_min: int = 60,
                 margin_steps: int = 2, persistence_h: float = 2.0, arrivals: bool = True,
                 arrival_h: float = 1.5, program: str = "per_ev") -> None:
        if arrival_h <= 0:
            raise ValueError(f"arrival_h must be positive, not {arrival_h}")
        if program not in PROGRAMS:
            raise ValueError(f"unknown program {program!r}; choose one of {', '.join(PROGRAMS)}")
        self.program = program
        self.horizon_h = horizon_h
        self.arrivals = arrivals
        self.arrival_h = arrival_h
        self.margin_steps = margin_steps
        self.persistence_h = persistence_h
        self.fine_steps = fine_steps
        self.coarse_min = coarse_min
        self.solve_seconds: list[float] = []  # one entry per decision: the time to build and solve
        self.failures = 0  # decisions whose program the solver did not solve (acted like greedy)

    def reset(self, config: Config, case: Case) -> None:
        self.case = Case(case)
        self.solve_seconds = []
        self.failures = 0
        self._config = config


    # -- the horizon --------------------------------------------------------------------------------

    def _blocks(self, d: Decision) -> tuple[np.ndarray, np.ndarray]:
        """(start, length) of every block in simulation steps from now."""
        if self.horizon_h is None:
            steps = d.steps_to_midnight if d.steps_to_midnight is not None else (
                (MINUTES_PER_DAY - d.minute_of_day) // d.step_min)
        else:
            steps = round(self.horizon_h * 60 / d.step_min)
        steps = max(steps, d.signal_kw.size)  # at least the control step being decided
        fine = min(steps, max(self.fine_steps, d.signal_kw.size))
        coarse = max(1, self.coarse_min // d.step_min)
        starts = list(range(fine))
        lens = [1] * fine
        k = fine
        while k < steps:
            n = min(coarse, steps - k)
            starts.append(k)
            lens.append(n)
            k += n
        return np.asarray(starts, dtype=np.int64), np.asarray(lens, dtype=np.int64)

    def _signal(self, d: Decision, starts: np.ndarray, lens: np.ndarray) -> np.ndarray:
        """Mean signal of every block: the reference, or the PV forecast (persistence over the control step)."""
        total = int(starts[-1] + lens[-1])
        ahead = np.zeros(total)
        known = np.asarray(d.ahead_kw if d.ahead_kw is not None else d.signal_kw, dtype=np.float64)[:total]
        ahead[: known.size] = known
        if d.case is Case.pv:
            # Smart persistence: today's clear-sky index as the latest sample shows it, fading into the
            # forecast class's mean index (what `ahead_kw` carries) with time constant `persistence_h`.
            kappa_class = self._config.pv.class_clear_sky_index[int(d.select(("I2",))[0]) - 1]
            if kappa_class > 0:
                clear = ahead / kappa_class
                kappa_now = d.signal_kw[0] / clear[0] if clear[0] > 1e-6 else kappa_class
                w = np.exp(-np.arange(total) * d.step_min / 60.0 / self.persistence_h)
                ahead = clear * (w * kappa_now + (1.0 - w) * kappa_class)
            ahead[: d.signal_kw.size] = d.signal_kw  # the latest sample held over the step being decided
        return np.add.reduceat(ahead, starts) / lens

    # -- acting ---------------------------------------------------------------------------------------

    def plan(self, d: Decision) -> np.ndarray:
        """The program's fleet power (kW) for each simulation step of the control step being decided."""
        t0 = time.perf_counter()
        starts, lens = self._blocks(d)
        view, step_h = d.view, d.step_min / 60.0
        evs = np.flatnonzero(d.sets.can_charge)
        if evs.size == 0:
            self.solve_seconds.append(time.perf_counter() - t0)
            return np.full(d.signal_kw.size, d.sets.fixed_kw)
        signal = self._signal(d, starts, lens)
        # Steps each EV is still here, from now (the departure dispatch plans with: the declared one, or a driver
        # model's belief; whole steps, as dispatch counts them), less the margin.
        here = np.maximum(0.0, (view.departure_min[evs] - d.now_min) / d.step_min - self.margin_steps)
        # Dispatch charges a critical EV through the control step whatever its margin (or a believed departure
        # that has come): the program counts its draw there instead of planning the signal without it (on real
        # drivers with a driver model, many stays are due within the margin).
        here = np.where(d.sets.critical[evs], np.maximum(here, d.signal_kw.size), here)
        frac = np.clip(here[:, None] - starts[None, :], 0.0, lens[None, :]) / lens[None, :]  # (EVs, blocks)
        ev_i, blk = np.nonzero(frac > 0)
        cap = view.max_power_kw[evs][ev_i] * frac[ev_i, blk]
        energy = lens[blk] * step_h  # kWh per kW of p over its block
        horizon_steps = float(starts[-1] + lens[-1])
        after = np.maximum(0.0, here - horizon_steps) * step_h * view.max_power_kw[evs]
        room = view.energy_to_full_kwh[evs]
        step_kwh = view.max_power_kw[evs] * step_h
        # Dispatch charges whole steps: a need takes ceil(need / step) of them (the last may fill the EV).
        whole = np.minimum(room, np.ceil(view.energy_needed_kwh[evs] / step_kwh - 1e-6) * step_kwh)
        need = np.minimum(np.maximum(0.0, whole - after), room)
        # An EV whose need is out of reach even at full power takes all it can (dispatch makes it critical).
        reach = np.bincount(ev_i, weights=cap * energy, minlength=evs.size)
        need = np.minimum(need, reach)
        if self.arrivals and d.arrivals_kwh is not None:
            ev_i, blk, cap, energy, need, room = self._expected(d, starts, lens, ev_i, blk, cap, energy, need, room)
        # Non-followers draw a fixed load (d.sets.fixed_kw): the program shares out the rest, and adds it back.
        fixed = d.sets.fixed_kw
        limit = self._config.site.max_kw
        if fixed:
            signal = np.maximum(signal - fixed, 0.0)
        limit_kw = None if limit is None else d.sets.free_kw
        if self.program == "envelope" and d.case is not Case.pv:
            spans, low, high, block_cap = envelope(ev_i, blk, cap, energy, need, room, lens.size)
            plan = self._solve_envelope(spans, low, high, block_cap, signal, lens, d.step_min / 60.0, limit_kw)
        else:
            plan = self._solve(d.case, ev_i, blk, cap, energy, need, room, signal, lens, room.size, limit_kw)
        if fixed:
            plan = plan + fixed
        self.solve_seconds.append(time.perf_counter() - t0)
        fine = np.flatnonzero(lens == 1)[: d.signal_kw.size]
        out = np.zeros(d.signal_kw.size)
        out[: fine.size] = plan[fine]
        return out

    def _expected(self, d: Decision, starts: np.ndarray, lens: np.ndarray, ev_i: np.ndarray, blk: np.ndarray,
                  cap: np.ndarray, energy: np.ndarray, need: np.ndarray, room: np.ndarray) -> tuple[np.ndarray, ...]:
        """The program's EVs with the expected arrivals appended: one EV per block that brings energy, which
        plugs in at the next control step after the block (no arrival is commanded before the next decision) and
        must take all of it by the horizon's end, at most at its energy over `arrival_h` (kW)."""
        total = int(starts[-1] + lens[-1])
        steps = np.zeros(total)
        known = np.asarray(d.arrivals_kwh, dtype=np.float64)[:total]
        steps[: known.size] = known
        brought = np.add.reduceat(steps, starts)
        new = np.flatnonzero(brought > 1e-9)
        if new.size == 0:
            return ev_i, blk, cap, energy, need, room
        plug = np.maximum(starts[new] + lens[new], d.signal_kw.size)  # steps from now each arrival EV plugs in
        ends = (starts + lens).astype(np.float64)
        frac = np.clip(ends[None, :] - plug[:, None], 0.0, lens[None, :]) / lens[None, :]  # (arrival EVs, blocks)
        a_i, a_blk = np.nonzero(frac > 0)
        a_cap = brought[new][a_i] / self.arrival_h * frac[a_i, a_blk]
        a_energy = lens[a_blk] * (d.step_min / 60.0)
        reach = np.bincount(a_i, weights=a_cap * a_energy, minlength=new.size)
        keep = reach > 0  # an arrival EV with no block left in the horizon is dropped
        index = np.cumsum(keep) - 1 + room.size
        ok = keep[a_i]
        return (np.concatenate([ev_i, index[a_i[ok]]]), np.concatenate([blk, a_blk[ok]]),
                np.concatenate([cap, a_cap[ok]]), np.concatenate([energy, a_energy[ok]]),
                np.concatenate([need, np.minimum(brought[new], reach)[keep]]),
                np.concatenate([room, brought[new][keep]]))

    def act(self, decision: Decision) -> int:
        """The count whose predicted power scores best against the plan, by the case's own reward (tracking:
        closest to the planned power; PV: covers the planned PV use with the fewest EVs). A program the
        solver gives up on (it happens, rarely, on a degenerate fleet) is counted, and the step acts like
        greedy: a controller in production has to act every step."""
        try:
            target = self.plan(decision)
        except MPCError:
            self.failures += 1
            return decision.greedy_action
        kw = decision.predicted_fleet_kw[decision.n_min : decision.n_max + 1]
        return decision.n_min + int(np.argmax(reward(decision.case, kw, target[None, :]).sum(axis=1)))

    # -- the programs ---------------------------------------------------------------------------------

    @staticmethod
    def _solve(case: Case, ev_i: np.ndarray, blk: np.ndarray, cap: np.ndarray, energy: np.ndarray,
               need: np.ndarray, room: np.ndarray, signal: np.ndarray, lens: np.ndarray, n_evs: int,
               limit_kw: float | None = None) -> np.ndarray:
        """Fleet kW per block. Variables: p (one per EV-block pair), then one per block (y or u).

        `limit_kw`: the site's power limit, a cap on every block's fleet power (Σ_i p_ib)."""
        m, nb = ev_i.size, signal.size
        ar = np.arange
        # Energy rows: −Σ_b e·p ≤ −need and Σ_b e·p ≤ room, one pair per EV.
        e_rows = sp.csc_matrix((energy, (ev_i, ar(m))), shape=(n_evs, m + nb))
        # The site limit: Σ_i p_ib ≤ limit per block (a row per block over the block's EV pairs).
        cap_rows = None if limit_kw is None else sp.csc_matrix((np.ones(m), (blk, ar(m))), shape=(nb, m + nb))
        if case is Case.pv:
            from scipy.optimize import linprog

            # u_b ≤ F_b (bound), u_b − Σ_i p_ib ≤ 0; maximise Σ len·u − GRID_COST·Σ e·p.
            link = sp.csc_matrix((np.concatenate([-np.ones(m), np.ones(nb)]),
                                  (np.concatenate([blk, ar(nb)]), np.concatenate([ar(m), m + ar(nb)]))),
                                 shape=(nb, m + nb))
            a_ub = sp.vstack([-e_rows, e_rows, link]).tocsc()
            b_ub = np.concatenate([-need, room, np.zeros(nb)])
            if cap_rows is not None:
                a_ub = sp.vstack([a_ub, cap_rows]).tocsc()
                b_ub = np.concatenate([b_ub, np.full(nb, limit_kw)])
            # PV used sooner is worth a little more than PV used later: the forecast may not come true.
            sooner = lens * EARLIER_PV ** (np.cumsum(lens) - lens)
            cost = np.concatenate([GRID_COST * energy, -sooner])
            bounds = np.column_stack([np.zeros(m + nb), np.concatenate([cap, np.maximum(signal, 0.0)])])
            res = linprog(cost, A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs")
            if res.status != 0:
                raise MPCError(f"HiGHS: {res.message}")
            x = res.x[:m]
        else:
            import clarabel

            # y_b − Σ_i p_ib = 0; minimise Σ len·(y − ref)² = Σ len·y² − 2·len·ref·y + const.
            link = sp.csc_matrix((np.concatenate([-np.ones(m), np.ones(nb)]),
                                  (np.concatenate([blk, ar(nb)]), np.concatenate([ar(m), m + ar(nb)]))),
                                 shape=(nb, m + nb))
            bounds_up = sp.csc_matrix((np.ones(m), (ar(m), ar(m))), shape=(m, m + nb))
            a = sp.vstack([link, -e_rows, e_rows, bounds_up, -bounds_up]).tocsc()
            b = np.concatenate([np.zeros(nb), -need, room, cap, np.zeros(m)])
            n_rows = 2 * n_evs + 2 * m
            if cap_rows is not None:
                a = sp.vstack([a, cap_rows]).tocsc()
                b = np.concatenate([b, np.full(nb, limit_kw)])
                n_rows += nb
            w = lens.astype(np.float64)
            p_mat = sp.csc_matrix((2.0 * w, (m + ar(nb), m + ar(nb))), shape=(m + nb, m + nb))
            q = np.concatenate([np.zeros(m), -2.0 * w * signal])
            x = _clarabel(p_mat, q, a, b, [clarabel.ZeroConeT(nb), clarabel.NonnegativeConeT(n_rows)])[:m]
        return np.bincount(blk, weights=x, minlength=nb)

    @staticmethod
    def _solve_envelope(spans: np.ndarray, low: np.ndarray, high: np.ndarray, block_cap: np.ndarray,
                        signal: np.ndarray, lens: np.ndarray, step_h: float,
                        limit_kw: float | None = None) -> np.ndarray:
        """Fleet kW per block within the envelope (`envelope`): x_b ∈ [0, cap_b] (and the site limit), and the energy
        of each span of blocks [j, k] (Σ_{j≤b≤k} len_b·step_h·x_b) within [low, high]; the tracking QP of `_solve`."""
        nb = signal.size
        w = lens * step_h  # kWh per kW of x over its block
        top = block_cap if limit_kw is None else np.minimum(block_cap, limit_kw)
        blocks = np.arange(nb)
        inside = (blocks[None, :] >= spans[:, :1]) & (blocks[None, :] <= spans[:, 1:])
        rows = np.where(inside, w[None, :], 0.0)
        lo_b, hi_b = low - ENVELOPE_TOL_KWH, np.maximum(high, low) + ENVELOPE_TOL_KWH
        import clarabel

        # Two dozen columns: the constraint matrix is built dense and converted once (scipy's sparse stacking
        # cost more than the solve).
        eye = np.eye(nb)
        a = sp.csc_matrix(np.vstack([-rows, rows, eye, -eye]))
        b = np.concatenate([-lo_b, hi_b, top, np.zeros(nb)])
        p_mat = sp.csc_matrix((2.0 * lens.astype(np.float64), (blocks, blocks)), shape=(nb, nb))
        q = -2.0 * lens * signal
        return np.clip(_clarabel(p_mat, q, a, b, [clarabel.NonnegativeConeT(b.size)]), 0.0, top)


def _clarabel(p_mat: sp.csc_matrix, q: np.ndarray, a: sp.csc_matrix, b: np.ndarray, cones: list) -> np.ndarray:
    """Clarabel's solution of min ½xᵀPx + qᵀx s.t. b − Ax ∈ cones, quietly and within 400 iterations; anything
    but solved is an `MPCError`."""
    import clarabel

    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.max_iter = 400
    sol = clarabel.DefaultSolver(p_mat, q, a, b, cones, settings).solve()
    if str(sol.status) not in ("Solved", "AlmostSolved"):
        raise MPCError(f"Clarabel: {sol.status}")
    return np.asarray(sol.x)


def envelope(ev_i: np.ndarray, blk: np.ndarray, cap: np.ndarray, energy: np.ndarray, need: np.ndarray,
             room: np.ndarray, n_blocks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The fleet's energy envelope of the per-EV program's pairs (EV `ev_i` may take up to `cap` kW in block `blk`,
    `energy` kWh per kW there; it takes at least `need` and at most `room` kWh in all): for each span of blocks
    [j, k] (`spans`, rows (j, k): from the first block to each block, and from each block to the last), the least
    energy the EVs must take in it (each its need less what it could take outside it) and the most they can (each
    its room or what it could take in it, whichever is less); and the most power they can take in each block.
    The spans from the start bound what the fleet can have taken by a time, those to the end what it can still take
    after one (an EV that leaves takes its room with it). Every span would bound it tighter still, at n²/2 rows
    instead of 2n: on two synthetic load days (seed 3, 25 EVs) every span took the per-EV program's action at every
    step, these spans at 98.6 % of them (and tracked a little better); at 100 EVs (seed 4) both took all of them."""
    n = need.size
    reach = np.bincount(ev_i * n_blocks + blk, weights=cap * energy, minlength=n * n_blocks).reshape(n, n_blocks)
    so_far = np.concatenate([np.zeros((n, 1)), np.cumsum(reach, axis=1)], axis=1)  # before each block, and in all
    last = np.arange(n_blocks)
    j = np.concatenate([np.zeros(n_blocks, dtype=np.int64), last[1:]])  # from the start, and to the end
    k = np.concatenate([last, np.full(n_blocks - 1, n_blocks - 1)])
    spans = np.column_stack([j, k])
    within = so_far[:, k + 1] - so_far[:, j]  # (EVs, spans): what each EV could take in each span
    high = np.minimum(within, room[:, None]).sum(axis=0)
    low = np.maximum(0.0, need[:, None] - (so_far[:, -1:] - within)).sum(axis=0)
    return spans, low, high, np.bincount(blk, weights=cap, minlength=n_blocks)


def decision_seconds(policy: MPC) -> float:
    """Median build-and-solve time of the decisions so far (NaN before any)."""
    s = policy.solve_seconds
    return float(np.median(s)) if s else math.nan
