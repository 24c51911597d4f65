"""Many sites over a router mesh in lockstep (issue 16 part 7): control-step times per site and for the portfolio.

    python benchmarks/bench_mesh.py [--sites 10] [--evs 10000] [--routers 2] [--days 1] [--batch] [--case pv]

`evfleet up --sites N --routers M` as it runs (services.mesh: M routers meshed, N sites each with its stations,
PV feed and aggregator as processes, site i on router i mod M), seeds 1 … N, greedy, `--speed 0`; a watcher on the
last router records every site's ticks and acks as they pass. Prints, per site and for all sites together:

- control step: wall time from a control step's first tick to the next control step's first tick (statuses out,
  decision, commands back, both simulation steps), p50 / p99 / max, over the run's control steps after the first;
- portfolio: the time from the moment every site had started control step c to the moment every site had
  started c+1 (the sites run side by side, each in its own lockstep);
- lost: steps any site's stations ran on the fail-safe (an ack that did not come) and statuses or commands
  missing from the stations' counts (each `charger_sim_stats.json`).

Target: at most 1 s per control step for all sites together, nothing lost. It is heavy (N × 3 processes and the
routers on one machine): run it alone.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

from common.model.config import Case, Config
from common.wire.bus import BusConfig, free_port, open_session
from services.mesh import SiteEntry, SitesFile, plan_mesh
from services.runner import UpOptions


def _pcts(x: list[float]) -> str:
    if not x:
        return "      —"
    a = np.asarray(x)
    return f"{np.percentile(a, 50):6.3f} / {np.percentile(a, 99):6.3f} / {a.max():6.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sites", type=int, default=10)
    ap.add_argument("--evs", type=int, default=10_000)
    ap.add_argument("--routers", type=int, default=2)
    ap.add_argument("--days", type=int, default=1)
    ap.add_argument("--case", choices=[c.value for c in Case], default="pv")
    ap.add_argument("--batch", action="store_true", help="columnar status and command batches")
    args = ap.parse_args()
    case = Case(args.case)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "mesh"
        base = UpOptions(case=case, policy="greedy", model=None, days=args.days, speed=0.0, out=out,
                         batch=args.batch, start_timeout_s=600.0, ack_timeout_s=600.0)
        spec = SitesFile(routers=args.routers, sites=[SiteEntry(name=f"site-{i}", seed=1 + i, evs=args.evs)
                                                      for i in range(args.sites)])
        mesh = plan_mesh(base, Config(), None, spec, [free_port() for _ in range(args.routers)])
        ticks: dict[str, dict[int, float]] = {s.name: {} for s in mesh.sites}
        lock = threading.Lock()
        session: dict[str, object] = {}

        def on_tick(sample) -> None:
            site = str(sample.key_expr).split("/")[1]
            m = msgpack.unpackb(sample.payload.to_bytes())
            with lock:
                ticks[site].setdefault(m["step"], time.monotonic())

        def watch(procs) -> None:
            cm = open_session(BusConfig(site="bench", connect=(mesh.endpoint(args.routers - 1),)))
            z = cm.__enter__()
            session["cm"], session["sub"] = cm, z.declare_subscriber("evfleet/*/clock", on_tick)

        t0 = time.monotonic()
        try:
            mesh.run(on_start=watch)
        finally:
            if "cm" in session:
                session["sub"].undeclare()  # type: ignore[attr-defined]
                session["cm"].__exit__(None, None, None)  # type: ignore[attr-defined]
        wall = time.monotonic() - t0
        spc = Config().time.steps_per_control
        total = args.days * Config().time.steps_per_day
        print(f"{args.sites} sites × {args.evs:,} EVs over {args.routers} routers, {case.value}, greedy, "
              f"{'columnar batches' if args.batch else 'one message per EV'}, {args.days} day(s): {wall:.1f} s wall")
        print(f"{'site':<10} {'control step p50 / p99 / max s':>32} {'fail-safe steps':>16} {'lost':>6}")
        starts: dict[str, np.ndarray] = {}
        lost_all = 0
        for s in mesh.sites:
            stats = json.loads((s.opts.out / "logs" / "charger_sim_stats.json").read_text())
            t = ticks[s.name]
            starts[s.name] = np.array([t.get(k, np.nan) for k in range(0, total + 1, spc)])
            steps = np.diff(starts[s.name])[1:]  # after the first control step (start-up)
            lost = stats["statuses"] - stats["steps"] * args.evs - args.evs  # the closing tick's statuses too
            lost_all += abs(lost) + stats["ack_lost"]
            print(f"{s.name:<10} {_pcts([x for x in steps.tolist() if x == x]):>32} {stats['orphan_steps']:>16} "
                  f"{abs(lost) + stats['ack_lost']:>6}")
        together = np.nanmax(np.vstack(list(starts.values())), axis=0)
        print(f"{'portfolio':<10} {_pcts(np.diff(together)[1:].tolist()):>32} {'':>16} {lost_all:>6}")


if __name__ == "__main__":
    main()
