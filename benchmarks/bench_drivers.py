"""The driver model's cost (docs/design.md §9.7): fit and predict at 100 and 10,000 stays, and a decision with it.

    python benchmarks/bench_drivers.py [--repeats N]

Stays are drawn as a site's would be (arrivals on working hours, declared stays, 100 stations, 400 drivers);
the model is the default one (11 levels × 2 targets, 100 boosting iterations each). Prints the fit time, the
time to predict every stay at once and the time of the prediction control makes when stays plug in (one
batch of 5 stays); then the decision of a 100-EV commute fleet with the driver model against without it,
p50 and p99 of `decide` + greedy over a simulated day (CPU time of the deciding thread, so that other jobs on a
shared machine do not inflate it), measured in one run, and their ratio. The target: a
decision with the driver model stays ≤ 2 ms at 100 EVs.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.control.registry import make_policy
from common.learn.drivers import DriverModel, table_facts
from common.model.config import Case, Config
from common.model.history import SessionTable
from common.sim.simulator import FleetSim, control_steps

TARGET_MS = 2.0


def stays(n: int, seed: int = 0) -> SessionTable:
    rng = np.random.default_rng(seed)
    day = np.sort(rng.integers(0, max(1, n // 30), n))
    arrive = day * 1440 + 420 + rng.integers(0, 240, n) // 10 * 10
    declared = arrive + rng.integers(4, 10, n) * 60
    real = np.where(rng.random(n) < 0.5, declared - rng.integers(1, 4, n) * 60, declared + rng.integers(0, 3, n) * 60)
    depart = np.maximum(real, arrive + 10) - (np.max(real) + 10)  # every stay over before minute 0
    shift = depart - np.maximum(real, arrive + 10)
    req = rng.uniform(5, 30, n)
    station = [f"S{i}" for i in rng.integers(0, 100, n)]
    user = [f"U{i}" for i in rng.integers(0, 400, n)]
    return SessionTable(station, user, np.zeros(n, dtype=np.int64), arrive + shift, depart, declared + shift, req,
                        np.zeros(n, dtype=bool), np.full(n, 5.0), np.minimum(req, rng.uniform(3, 30, n)),
                        np.zeros(n, dtype=bool))


def best(f, repeats: int) -> float:
    out = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        out = min(out, time.perf_counter() - t0)
    return out


def decision_ms(drivers: object, days: int = 1) -> np.ndarray:
    cfg = Config(seed=1)
    sim = FleetSim(cfg, Case.load, drivers=drivers)
    policy = make_policy("greedy")
    policy.reset(cfg, Case.load)
    d = sim.reset()
    times = []
    for _ in range(control_steps(cfg, days + 1)):
        t0 = time.thread_time()  # this thread's CPU time: what other jobs on a shared machine do not inflate
        d = sim.control.decide(sim.fleet.now)
        a = policy.act(d)
        times.append(time.thread_time() - t0)
        sim._decision = d
        d, _, _ = sim.step(a)
    return 1000 * np.array(times[control_steps(cfg, 1):])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cfg = Config()
    cal = cfg.time.calendar()
    print(f"{'stays':>7} {'fit s':>8} {'predict all ms':>15} {'predict 5 ms':>13}")
    model = None
    for n in (100, 10_000):
        table = stays(n)
        model = DriverModel(min_samples_leaf=min(20, n // 5))
        fit_s = best(lambda t=table, m=model: m.fit(t, cal), 1 if n > 1000 else args.repeats)
        facts = table_facts(table, cal)
        few = table_facts(table, cal, np.arange(5))
        all_ms = 1000 * best(lambda m=model, f=facts: m.stay_quantiles(f), args.repeats)
        few_ms = 1000 * best(lambda m=model, f=few: m.stay_quantiles(f), args.repeats * 10)
        print(f"{n:>7} {fit_s:>8.2f} {all_ms:>15.1f} {few_ms:>13.3f}")
    plain, with_model = decision_ms(None), decision_ms(model)
    p = lambda a, q: float(np.percentile(a, q))  # noqa: E731
    print(f"decision of 100 EVs (decide + greedy), CPU ms: without the driver model p50 {p(plain, 50):.3f} p99 "
          f"{p(plain, 99):.3f}; with it p50 {p(with_model, 50):.3f} p99 {p(with_model, 99):.3f} "
          f"({p(with_model, 50) / p(plain, 50):.2f}× at p50); target ≤ {TARGET_MS:g} ms: "
          f"{'met' if p(with_model, 99) <= TARGET_MS else 'NOT met'}")


if __name__ == "__main__":
    main()
