"""Control-step time while a night's refit runs, in a thread of the aggregator or in a process of its own (issue 23).

    python benchmarks/bench_refit.py [--steps 300] [--pace 0.05] [--trees 50] [--iterations 25]

A live site of the bundled Caltech sessions (49 stations, from 2020-02-25): its history is built first (three
days through the live path, `tests/services/site_harness.py`), then a control loop paced at `--pace` wall s
(the stations' statuses applied, `control_live`, the step recorded) runs `--steps` control steps three times:
with no refit, with the night's work (`services.aggregator.nightly.run_night`: refit, driver-less gate on 3
days) running over and over in a thread of the same process, and in a child process (what `aggregator --live
--learn` does). Printed: p50 / p99 / max of the step time and of how late each step started, per mode.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.control.registry import make_policy
from common.learn.fqi import FittedQIteration
from common.model.config import Case
from common.sim.simulator import REFERENCE_DAYS_AHEAD, simulated_reference
from common.wire.messages import ChargeCommand, EVStatus, ReferenceSchedule
from services.aggregator.autonomy import SiteLearning, SiteLog
from services.aggregator.core import AggregatorCore
from services.aggregator.nightly import run_night
from services.charger_sim.service import Stations
from tests.services.site_harness import run_site, sessions_config


class _NoNights(SiteLearning):
    def _spawn(self, day: int) -> None:
        pass


def build(db: Path, trees: int, iterations: int):
    cfg = sessions_config("2020-02-25")
    site = _NoNights(db, "bench", cfg, Case.load, FittedQIteration(n_estimators=trees, n_iterations=iterations),
                     log=lambda m: None)
    run_site(cfg, Case.load, 3, site, site.policy)
    site.close()
    return cfg


def control_loop(cfg, db: Path, steps: int, pace: float) -> tuple[np.ndarray, np.ndarray]:
    """(step seconds, late seconds) of `steps` paced control steps recorded into `db`."""
    st = Stations(cfg)
    core = AggregatorCore(cfg, Case.load, make_policy("greedy"))
    site = SiteLog(db, "loop", cfg, Case.load, log=lambda m: None)
    site.attach(core)
    start, step_s, kw = simulated_reference(cfg, Case.load, 0, 4 + REFERENCE_DAYS_AHEAD)
    core.on_reference(ReferenceSchedule(seq=1, time=st.clock.step_epoch(0), start=start, step_s=step_s,
                                        values_kw=[float(x) for x in kw]))
    validity = 25 * 60.0
    took, late = [], []
    t_next = time.monotonic()
    seq = 0
    for k in range(2 * steps):
        st.fleet.advance_events()
        now = st.clock.step_epoch(k)
        statuses = [EVStatus(**f) for f in st.status_fields(seq)]
        seq += st.n
        if k % 2 == 0:
            while (left := t_next - time.monotonic()) > 0:
                time.sleep(left)
            t0 = time.monotonic()
            late.append(t0 - t_next)
            for m in statuses:
                core.on_status(m)
            for _, c in core.control_live(now, validity).commands:
                st.apply(ChargeCommand(**c._asdict()))
            site.on_step(core, late[-1], None)
            took.append(time.monotonic() - t0)
            t_next += pace
        else:
            for m in statuses:
                core.on_status(m)
            core.admit_live(now, validity)
        st.charge()
    site.close()
    return np.array(took), np.array(late)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--pace", type=float, default=0.05)
    ap.add_argument("--trees", type=int, default=50)
    ap.add_argument("--iterations", type=int, default=25)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    try:
        db = tmp / "site.sqlite"
        cfg = build(db, a.trees, a.iterations)
        t = time.monotonic()
        run_night(db, 2, log=lambda m: None)
        night_s = time.monotonic() - t
        print(f"a night's work: {night_s:.1f} s (Q refit on 3 days, {a.trees} trees × {a.iterations} iterations, gate "
              f"on 3 days); control steps paced at {a.pace * 1000:.0f} ms, {a.steps} per mode")
        rows = {}
        for mode in ("none", "thread", "process"):
            stop = threading.Event()

            def nights(mode: str = mode, stop: threading.Event = stop) -> None:
                while not stop.is_set():
                    if mode == "thread":
                        run_night(db, 2, log=lambda m: None)
                    else:
                        subprocess.run([sys.executable, "-m", "services.aggregator.nightly", str(db), "--day", "2"],
                                       capture_output=True, check=False)

            worker = threading.Thread(target=nights, daemon=True) if mode != "none" else None
            if worker is not None:
                worker.start()
                time.sleep(0.5)
            took, late = control_loop(cfg, tmp / f"loop-{mode}.sqlite", a.steps, a.pace)
            stop.set()
            if worker is not None:
                worker.join()
            rows[mode] = (took * 1000, late * 1000)
        print(f"{'refit':>8} | step ms p50   p99   max | late ms p99   max")
        for mode, (took, late) in rows.items():
            print(f"{mode:>8} | {np.percentile(took, 50):8.2f} {np.percentile(took, 99):5.1f} {took.max():5.1f} | "
                  f"{np.percentile(late, 99):8.1f} {late.max():5.1f}")
        base = np.percentile(rows["none"][0], 99)
        print(f"p99 ratio to no refit: thread {np.percentile(rows['thread'][0], 99) / base:.1f}×, process "
              f"{np.percentile(rows['process'][0], 99) / base:.1f}×")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
