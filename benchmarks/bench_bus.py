"""The services over the bus against the in-process simulator (issue 5's targets).

    python benchmarks/bench_bus.py [--days N] [--case load|ramp|pv] [--evs 100,10000] [--batch]

A router, the aggregator and pv_feed run as separate processes (as `evfleet up` starts them); the
charger_sim runs here so that every lockstep round trip can be timed. Prints per fleet size:
simulated days per second over the bus and in process, the control-step time (both simulation
steps: statuses in, commands out) p50/p99/max and how many took 1 s or more (the first control
step, which holds the start-up warm-up, apart), the aggregator's decision latency at control steps
(tick out → ack back: statuses folded in, state, policy, dispatch, commands published) p50/p99,
EV statuses and commands handled per second (a columnar batch counts its EVs), and messages lost.
Targets: a 100-EV day in under 5 s; every 10,000-EV control step in under 1 s; nothing lost.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.sim.simulator import simulate
from common.wire.bus import BusConfig, free_port
from services.charger_sim.service import SimOptions, run_charger_sim


def _wait_router(port: int, timeout_s: float = 30.0) -> None:
    import socket

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError("router did not start")


def bench(n_evs: int, days: int, case: Case, batch: bool) -> dict:
    config = Config(seed=1, case=case).with_fleet_size(n_evs)
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    common = ["--site", "bench", "--connect", ep, "--seed", "1", "--evs", str(n_evs)]
    py = [sys.executable, "-m", "services"]
    procs = [subprocess.Popen([*py, "router", "--listen", ep], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        _wait_router(port)
        procs += [
            subprocess.Popen([*py, "aggregator", "--case", case.value, "--policy", "greedy", *common],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL),
            subprocess.Popen([*py, "pv-feed", *common], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL),
        ]
        rounds: list[tuple[int, float, float]] = []
        bus = BusConfig(site="bench", connect=(ep,))
        opts = SimOptions(days=days, batch=batch, wait_for=("aggregator", "pv_feed"), ack_timeout_s=120)
        t0 = None

        def probe(k: int, sent: float, acked: float) -> None:
            nonlocal t0
            if t0 is None:
                t0 = sent  # from the first tick: start-up (imports, handshake) is not the bus's cost
            rounds.append((k, sent, acked))

        stats = run_charger_sim(config, bus, opts, probe=probe)
        wall = time.perf_counter() - t0
        for p in procs[1:]:
            p.wait(timeout=120)
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=10)
    spc = config.time.steps_per_control
    ticks = np.array([r[1] for r in rounds])
    # One control step: its spc simulation steps, end to end. The first one is reported apart: it
    # holds the warm-up (the PV model's first day in pv_feed, the aggregator learning 10,000 ids).
    control = np.diff(ticks[::spc])
    first, control = control[0], control[1:]
    latency = np.array([r[2] - r[1] for r in rounds if r[0] % spc == 0 and r[0] > 0])
    msgs = stats["statuses"] + stats["commands"] + 2 * (len(rounds) + 1)  # + ticks and acks (+ PV, telemetry)
    simulate(config, make_policy("greedy"), 1, case)  # warm the PV model's caches and imports
    t1 = time.perf_counter()
    simulate(config, make_policy("greedy"), days, case)
    inproc = time.perf_counter() - t1
    return dict(evs=n_evs, days=days, bus_days_s=days / wall, inproc_days_s=days / inproc, wall=wall,
                step_p50=np.percentile(control, 50), step_p99=np.percentile(control, 99), step_max=control.max(),
                first=first, over_1s=int(np.count_nonzero(control >= 1.0)), n_steps=control.size,
                lat_p50=np.percentile(latency, 50) * 1e3, lat_p99=np.percentile(latency, 99) * 1e3,
                msgs_s=msgs / wall, lost=sum(stats["rejected"].values()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--days", type=int, default=1)
    ap.add_argument("--case", choices=[c.value for c in Case], default="pv")
    ap.add_argument("--evs", default="100,10000")
    ap.add_argument("--batch", action="store_true", help="batched statuses and commands (one message per step)")
    args = ap.parse_args()
    print(f"case {args.case}, greedy, {'batched' if args.batch else 'one message per EV'}")
    print(f"{'EVs':>6} {'days':>4} {'s/day bus':>10} {'days/s bus':>10} {'days/s in-proc':>14} "
          f"{'ctrl step p50/p99/max s':>24} {'≥1 s':>7} {'first s':>7} {'decision p50/p99 ms':>20} "
          f"{'EV msgs/s':>9} {'lost':>4}")
    for n in (int(x) for x in args.evs.split(",")):
        days = args.days if n <= 1000 else 1
        r = bench(n, days, Case(args.case), args.batch)
        print(f"{r['evs']:>6} {r['days']:>4} {r['wall'] / r['days']:>10.2f} {r['bus_days_s']:>10.3f} "
              f"{r['inproc_days_s']:>14.1f} {r['step_p50']:>8.3f}/{r['step_p99']:.3f}/{r['step_max']:.3f} "
              f"{r['over_1s']:>3}/{r['n_steps']:<3} {r['first']:>7.2f} "
              f"{r['lat_p50']:>11.1f}/{r['lat_p99']:.1f} {r['msgs_s']:>8.0f} {r['lost']:>4}")


if __name__ == "__main__":
    main()
