"""Decision time: the MPC's program every control step against one look-up of a learned Q-function.

    python benchmarks/bench_mpc.py [--cases load ramp pv] [--sizes 100 10000] [--seed 0] [--train-days 10]
                                   [--day 1] [--hours 0 2 4 ... 22] [--large-instants 4] [--repeats 3]
                                   [--timeout 300] [--paper-lookup] [--json FILE]

The paper's argument for learning: instead of solving an optimisation problem every period, look the
best action up. For every case and fleet size this benchmark builds `FleetSim(Config(seed).with_fleet_size(N))`,
steps it with greedy to realistic decision instants (every 2 hours of day 1 by default: 00:00 with
the fleet plugged in at home, 08:00 the morning arrivals at work, 12:00, 18:00 the evening arrivals
...) and times, at each instant, on freshly built decisions (a `Decision` caches r̂ and the fleet
power prediction, so every timing gets a decision of its own):

- `decide`: `Controller.decide` — observation to state, feasible set and signal ahead; every policy
  pays it, and it is the only part of a look-up that grows with the fleet beyond r̂;
- `greedy`: `decision.greedy_action` — the predicted fleet power and rewards r̂ of every action of
  H_t, which greedy and the residual learner both need;
- `fqi`: `QFunction.best(decision)` of a trained default learner, r̂ included (what acting costs);
- `forest`: the same look-up with r̂ already computed (the Q-function's own part);
- `mpc`: `MPC().act(decision)` — build and solve the program, then pick the count; `solve` is its
  `MPC.solve_seconds` entry (build and solve, without the count's selection);
- `envelope`: `MPC(program="envelope").act(decision)` — the same program on the fleet's energy envelope (a
  power per block instead of per EV and block), timed in this process, interleaved with the look-ups; tracking
  cases only (the PV case keeps the per-EV LP).

Each figure is the best of `--repeats` at an instant (the MPC at fleets of more than 1,000 EVs:
`--large-repeats`), so that a burst of load from another job does not count; p50 and p90 are over the
instants. The ratios MPC / FQI are per instant (both timed at the same instant, one right after the
other) and their median is reported, without and with `decide` (end to end).

The Q-function is trained on 100 EVs (`train(Config(seed).with_fleet_size(100), case, --train-days,
FittedQIteration(random_state=seed))`): its look-up reads greedy's action ± the action window, so its
cost does not depend on the fleet size beyond `decide` and r̂, timed apart. With `--paper-lookup` the
paper's learner (`FittedQIteration.paper()`, Q over all of H_t) is trained the same way and timed too
(`paper`, r̂ precomputed, as the paper's Q does not use it).

The MPC runs in a worker process that simulates the same fleet to the same instants (checked: same
time, feasible set and state), so that a program too large to solve in `--timeout` seconds can be
stopped: the worker is killed and the MPC is skipped for the rest of that case and fleet size. The
worker and this process never run at the same time. At more than 1,000 EVs only `--large-instants`
instants are timed, the busy ones first (00:00, 08:00, 12:00, 18:00).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
import time
from collections.abc import Callable
from multiprocessing.connection import Connection

import numpy as np

from common.control.mpc import MPC
from common.control.policy import Decision
from common.learn.fqi import FittedQIteration
from common.learn.qfunction import QFunction
from common.learn.training import train
from common.model.config import MINUTES_PER_DAY, Case, Config
from common.sim.simulator import FleetSim

LARGE = 1000  # fleets above this many EVs are "large": capped instants, fewer MPC repeats
BUSY_HOURS = (0.0, 8.0, 12.0, 18.0)  # timed first when the instants are capped


def control_index(config: Config, day: int, hour: float) -> int:
    """The control step (from the epoch) at `hour` of `day`."""
    return day * config.time.controls_per_day + round(hour * 60 / config.time.control_step_min)


def pick_hours(hours: list[float], n_evs: int, large_instants: int) -> list[float]:
    """The instants timed at a fleet size: all of them, or at large fleets the busy ones first, capped."""
    if n_evs <= LARGE:
        return sorted(hours)
    ordered = [h for h in BUSY_HOURS if h in hours] + [h for h in hours if h not in BUSY_HOURS]
    return sorted(ordered[: max(0, large_instants)])


def state_digest(d: Decision) -> str:
    return hashlib.sha256(np.ascontiguousarray(d.state).tobytes()).hexdigest()[:16]


def advance(sim: FleetSim, decision: Decision, k: int, target: int) -> tuple[Decision, int]:
    """Step `sim` with greedy from control step `k` to `target`."""
    while k < target:
        decision, _, _ = sim.step(decision.greedy_action)
        k += 1
    return decision, k


def best_of(repeats: int, fn: Callable[[], object]) -> float:
    """The least wall time of `repeats` calls of `fn`."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


# -- the MPC's worker process -----------------------------------------------------------------------

def mpc_worker(conn: Connection, n_evs: int, case_value: str, seed: int) -> None:
    """Simulate the fleet under greedy; on ("time", k, repeats) advance to control step k and time the MPC."""
    import clarabel  # noqa: F401 - imported here once, so that no timing pays for it
    from scipy.optimize import linprog  # noqa: F401

    config = Config(seed=seed).with_fleet_size(n_evs)
    case = Case(case_value)
    sim = FleetSim(config, case)
    decision, k = sim.reset(), 0
    mpc = MPC()
    mpc.reset(config, case)
    conn.send({"started": True})
    while True:
        msg = conn.recv()
        if msg is None:
            return
        _, target, repeats = msg
        repeats = max(1, repeats)
        try:
            decision, k = advance(sim, decision, k, target)
            conn.send({"ready": True})
            act_s, solve_s, action = [], [], -1
            for _ in range(repeats):
                d = sim.control.decide(sim.fleet.now)
                t0 = time.perf_counter()
                action = mpc.act(d)
                act_s.append(time.perf_counter() - t0)
                solve_s.append(mpc.solve_seconds[-1])
            conn.send({"now_min": d.now_min, "n_min": d.n_min, "n_max": d.n_max, "state": state_digest(d),
                       "action": int(action), "act_s": min(act_s), "solve_s": min(solve_s)})
        except Exception as exc:  # reported in the table, the benchmark goes on
            conn.send({"error": f"{type(exc).__name__}: {exc}"})


class MPCWorker:
    """The worker process and its pipe; `time(k, repeats)` returns its reply, or None after a timeout."""

    def __init__(self, n_evs: int, case: Case, seed: int) -> None:
        ctx = mp.get_context("spawn")  # no fork of a process holding thread pools
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=mpc_worker, args=(child, n_evs, case.value, seed), daemon=True)
        self.proc.start()
        child.close()
        self.alive = True
        # Wait for its start-up (imports, the fleet): nothing is timed while it runs.
        if not self.conn.poll(600.0):
            self.kill()
            raise RuntimeError("the MPC worker did not start within 600 s")
        self.conn.recv()

    def time(self, k: int, repeats: int, timeout_s: float) -> dict | None:
        if not self.alive:
            return None
        self.conn.send(("time", k, repeats))
        # Advancing the simulation is not timed; a fleet that takes minutes to simulate is not the question.
        for limit in (max(timeout_s, 600.0), timeout_s):
            if not self.conn.poll(limit):
                self.kill()
                return None
            reply = self.conn.recv()
            if "error" in reply:
                return reply
        return reply

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(5)
        self.alive = False

    def close(self) -> None:
        if self.alive:
            self.conn.send(None)
            self.proc.join(30)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(5)
            self.alive = False


# -- the benchmark --------------------------------------------------------------------------------

def trained_q(case: Case, seed: int, days: int, paper: bool = False) -> tuple[QFunction, float]:
    """A Q-function trained on 100 EVs for `days` days, and the training's wall time."""
    learner = FittedQIteration.paper(random_state=seed) if paper else FittedQIteration(random_state=seed)
    t0 = time.perf_counter()
    result = train(Config(seed=seed).with_fleet_size(100), case, days, learner)
    return result.model.q_function(), time.perf_counter() - t0


def time_instants(case: Case, n_evs: int, seed: int, hours: list[float], day: int, q: QFunction,
                  q_paper: QFunction | None, repeats: int, mpc_repeats: int, timeout_s: float,
                  on_row: Callable[[dict], None]) -> list[dict]:
    """One row per instant: the wall time of each method there (seconds, best of the repeats)."""
    config = Config(seed=seed).with_fleet_size(n_evs)
    sim = FleetSim(config, case)
    env = MPC(program="envelope")
    env.reset(config, case)
    decision, k = sim.reset(), 0
    worker = MPCWorker(n_evs, case, seed)
    rows: list[dict] = []
    mpc_stopped = ""
    try:
        for hour in hours:
            decision, k = advance(sim, decision, k, control_index(config, day, hour))
            decide = lambda: sim.control.decide(sim.fleet.now)  # noqa: E731 - a fresh Decision, fresh caches
            q.best(decide())  # warm-up (first-call costs: imports, index caches)
            row: dict = {"case": case.value, "n_evs": n_evs, "seed": seed, "day": day, "hour": hour,
                         "now_min": decision.now_min, "n_min": decision.n_min, "n_max": decision.n_max,
                         "n_plugged": int(np.count_nonzero(decision.view.plugged))}
            t_decide, t_greedy, t_fqi, t_forest, t_paper, t_env = [], [], [], [], [], []
            for _ in range(repeats):  # the methods interleaved, so that a burst of load hits them alike
                t_decide.append(best_of(1, decide))
                d = decide()
                t_greedy.append(best_of(1, lambda d=d: d.greedy_action))
                d = decide()
                t_fqi.append(best_of(1, lambda d=d: q.best(d)))
                t_forest.append(best_of(1, lambda d=d: q.best(d)))  # r̂ is cached in d now
                if q_paper is not None:
                    t_paper.append(best_of(1, lambda d=d: q_paper.best(d)))
                if case is not Case.pv:  # the PV case keeps the per-EV LP (common/control/mpc.py)
                    d = decide()
                    t_env.append(best_of(1, lambda d=d: env.act(d)))
            row |= {"decide_s": min(t_decide), "greedy_s": min(t_greedy), "fqi_s": min(t_fqi),
                    "forest_s": min(t_forest), "paper_s": min(t_paper) if t_paper else None,
                    "envelope_s": min(t_env) if t_env else None,
                    "envelope_action": env.act(decide()) if t_env else None,
                    "fqi_action": q.best(decide()), "greedy_action": decide().greedy_action}
            reply = None if mpc_stopped else worker.time(k, mpc_repeats, timeout_s)
            if reply is None:
                mpc_stopped = mpc_stopped or f"timeout (> {timeout_s:g} s)"
                row |= {"mpc_s": None, "solve_s": None, "mpc_note": mpc_stopped}
            elif "error" in reply:
                row |= {"mpc_s": None, "solve_s": None, "mpc_note": reply["error"]}
            else:
                same = (reply["now_min"], reply["n_min"], reply["n_max"], reply["state"]) == (
                    decision.now_min, decision.n_min, decision.n_max, state_digest(decision))
                if not same:
                    raise RuntimeError(f"the MPC worker's fleet differs from this one at {hour:g} h: {reply}")
                row |= {"mpc_s": reply["act_s"], "solve_s": reply["solve_s"], "mpc_action": reply["action"],
                        "mpc_note": ""}
            if row["mpc_s"] is not None:
                row["ratio"] = row["mpc_s"] / row["fqi_s"]
                row["ratio_end_to_end"] = (row["decide_s"] + row["mpc_s"]) / (row["decide_s"] + row["fqi_s"])
            rows.append(row)
            on_row(row)
    finally:
        if mpc_stopped:
            worker.kill()
        else:
            worker.close()
    return rows


def _pct(xs: list[float], p: float) -> float:
    return float(np.percentile(xs, p)) if xs else float("nan")


METHODS = ("decide", "greedy", "fqi", "forest", "paper", "mpc", "solve", "envelope")


def summarise(rows: list[dict]) -> dict:
    out: dict = {"case": rows[0]["case"], "n_evs": rows[0]["n_evs"], "instants": len(rows),
                 "mpc_instants": sum(r["mpc_s"] is not None for r in rows)}
    for m in METHODS:
        xs = [r[f"{m}_s"] for r in rows if r.get(f"{m}_s") is not None]
        out[f"{m}_p50_s"], out[f"{m}_p90_s"] = _pct(xs, 50), _pct(xs, 90)
    ratios = [r["ratio"] for r in rows if "ratio" in r]
    e2e = [r["ratio_end_to_end"] for r in rows if "ratio_end_to_end" in r]
    out["ratio_p50"], out["ratio_min"] = _pct(ratios, 50), min(ratios) if ratios else float("nan")
    out["ratio_end_to_end_p50"] = _pct(e2e, 50)
    both = [r for r in rows if r.get("envelope_action") is not None and r.get("mpc_action") is not None]
    same = sum(r["envelope_action"] == r["mpc_action"] for r in both)
    out["envelope_same_action"] = same / len(both) if both else None
    return out


def _ms(x: float | None) -> str:
    return "—" if x is None or x != x else f"{x * 1e3:.2f}"


def _hhmm(minute: int) -> str:
    m = minute % MINUTES_PER_DAY
    return f"{m // 60:02d}:{m % 60:02d}"


def columns(paper: bool) -> list[str]:
    """The methods a table shows, in order."""
    return ["decide", "greedy", "fqi", "forest"] + (["paper"] if paper else []) + ["mpc", "solve", "envelope"]


def print_row_header(paper: bool) -> None:
    cols = columns(paper)
    print(f"{'case':<5} {'EVs':>6} {'time':>5} {'H_t':>12} " + " ".join(f"{c + ' ms':>10}" for c in cols)
          + f" {'mpc/fqi':>9}  note", flush=True)


def print_row(r: dict, paper: bool) -> None:
    cols = columns(paper)
    ratio = f"{r['ratio']:,.0f}×" if "ratio" in r else "—"
    bounds = f"[{r['n_min']}, {r['n_max']}]"
    print(f"{r['case']:<5} {r['n_evs']:>6} {_hhmm(r['now_min']):>5} {bounds:>12} "
          + " ".join(f"{_ms(r.get(c + '_s')):>10}" for c in cols) + f" {ratio:>9}  {r.get('mpc_note', '')}",
          flush=True)


def print_summary(summaries: list[dict], paper: bool) -> None:
    cols = columns(paper)
    print("\nms per decision, p50 / p90 over the instants (each the best of its repeats); "
          "MPC / FQI: median of the per-instant ratios")
    print(f"{'case':<5} {'EVs':>6} {'n':>3} " + " ".join(f"{c:>15}" for c in cols)
          + f" {'MPC/FQI':>9} {'e2e':>7}")
    for s in summaries:
        cells = [f"{_ms(s[f'{c}_p50_s'])} / {_ms(s[f'{c}_p90_s'])}" for c in cols]
        r, e = s["ratio_p50"], s["ratio_end_to_end_p50"]
        print(f"{s['case']:<5} {s['n_evs']:>6} {s['mpc_instants']:>3} " + " ".join(f"{c:>15}" for c in cells)
              + f" {(f'{r:,.0f}×' if r == r else '—'):>9} {(f'{e:,.1f}×' if e == e else '—'):>7}")
    print("e2e: (decide + mpc) / (decide + fqi), per instant, median. n: instants with an MPC timing.")
    same = [f"{s['case']} {s['n_evs']}: {s['envelope_same_action']:.0%}" for s in summaries
            if s.get("envelope_same_action") is not None]
    if same:
        print("envelope: the count the MPC's envelope program chose equals the per-EV program's at " + ", ".join(same)
              + " of the instants.")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", choices=[c.value for c in Case], default=[c.value for c in Case])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 10_000])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-days", type=int, default=10, help="days of training of the Q-function (100 EVs)")
    ap.add_argument("--day", type=int, default=1, help="the simulated day whose instants are timed (0: the epoch)")
    ap.add_argument("--hours", type=float, nargs="+", default=[float(h) for h in range(0, 24, 2)])
    ap.add_argument("--large-instants", type=int, default=4,
                    help=f"instants timed at more than {LARGE:,} EVs (busy hours first)")
    ap.add_argument("--repeats", type=int, default=3, help="timings per method and instant; the best counts")
    ap.add_argument("--large-repeats", type=int, default=1, help=f"MPC timings per instant above {LARGE:,} EVs")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds for one instant's MPC timings")
    ap.add_argument("--paper-lookup", action="store_true",
                    help="also train the paper's learner (FittedQIteration.paper()) and time its look-up over H_t")
    ap.add_argument("--json", default=None, help="write every instant's row and the summaries to this file")
    args = ap.parse_args()
    if any(h < 0 or h >= 24 for h in args.hours):
        ap.error("--hours must be in [0, 24)")
    rows: list[dict] = []
    summaries: list[dict] = []
    trained: dict[str, float] = {}

    def dump() -> None:
        if args.json:
            with open(args.json, "w", encoding="utf-8") as f:
                json.dump({"args": vars(args), "training_seconds": trained, "rows": rows, "summary": summaries},
                          f, indent=2)

    def on_row(row: dict) -> None:
        rows.append(row)
        print_row(row, args.paper_lookup)
        dump()

    for case in map(Case, args.cases):
        q, trained[case.value] = trained_q(case, args.seed, args.train_days)
        q_paper = None
        if args.paper_lookup:
            q_paper, trained[f"{case.value}/paper"] = trained_q(case, args.seed, args.train_days, paper=True)
        print(f"\n{case.value}: Q-function trained on 100 EVs, {args.train_days} days, seed {args.seed} "
              f"({trained[case.value]:.0f} s); window ±{q.window} EVs around greedy")
        print_row_header(q_paper is not None)
        for n in args.sizes:
            hours = pick_hours(args.hours, n, args.large_instants)
            if not hours:
                continue
            mpc_repeats = args.large_repeats if n > LARGE else args.repeats
            got = time_instants(case, n, args.seed, hours, args.day, q, q_paper, args.repeats, mpc_repeats,
                                args.timeout, on_row)
            summaries.append(summarise(got))
            dump()
    print_summary(summaries, args.paper_lookup)
    dump()


if __name__ == "__main__":
    main()
