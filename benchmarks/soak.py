"""Soak: a large fleet for days over the bus, with garbage on it and the aggregator killed once.

    python benchmarks/soak.py                      # 10,000 EVs, 3 days, 1% garbage, one kill -9
    python benchmarks/soak.py --evs 200 --days 2   # the reduced size CI runs (tests/services/test_soak.py)

Real processes on a loopback router, in lockstep at speed 0 (columnar gateway batches: at 10,000
EVs one message per EV misses the control-step target, see bench_bus.py): a router, the PV feed,
the learning aggregator (`--learn`, PV case) and the stations, plus a `services.chaos.Sprayer`
answering `--garbage` of the real messages with damaged ones. At `--kill-at` (a step between two
control steps, mid-run by default) the aggregator is killed with SIGKILL and started again
`--outage` seconds later on the same experience store; meanwhile the stations run on their
fail-safe. Prints the messages handled and rejected by each side, the lockstep decision latency
(tick out → ack in, at the stations), deadline misses and the experience rows against the control
steps an aggregator lived; writes the same as JSON with `--out`. Exit code 1 if a row is lost or
duplicated, or a deadline is missed.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.wire.bus import BusConfig, Inbox, Keys, free_port, open_session  # noqa: E402
from common.wire.guard import RateLimitedLog  # noqa: E402
from common.wire.messages import Tick  # noqa: E402
from services.aggregator.learn import lived_transitions  # noqa: E402
from services.chaos import Sprayer  # noqa: E402

SITE = "soak"
ABSENT_STEP_S = 0.1  # the stations' pace without an aggregator: the outage spans ~(outage + start-up) / 0.1 steps


def _service(args: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services", *args], cwd=ROOT, stdin=subprocess.DEVNULL,
                            stdout=log.open("w"), stderr=subprocess.STDOUT, start_new_session=True)


def soak(evs: int, days: int, garbage: float, kill_at: int | None, outage_s: float, out: Path,
         seed: int = 1, per_ev: bool = False) -> dict:
    from common.model.config import Config

    t = Config().time
    spd, spc = t.steps_per_day, t.steps_per_control
    total = days * spd
    if kill_at is None:
        kill_at = (total // 2) | 1  # mid-run, between two control steps
    if kill_at % spc == 0 or not 0 < kill_at < total:
        raise SystemExit(f"soak: --kill-at must be a step between two control steps inside the run, not {kill_at}")
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    common = ["--site", SITE, "--connect", ep, "--evs", str(evs), "--seed", str(seed)]
    agg_args = ["aggregator", "--case", "pv", "--learn", "--trees", "20", "--iterations", "10", "--no-sync-refit",
                "--out", str(out / "agg"), *common]
    out.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(out / "agg", ignore_errors=True)  # a fresh experience store: rows are counted against this run
    acks: list[tuple[int, int]] = []
    killed = threading.Event()
    procs: list[subprocess.Popen] = []
    bus = BusConfig(site=SITE, connect=(ep,))
    sprayer = Sprayer(bus, ratio=garbage, flood=0, seed=seed)
    t0 = time.monotonic()
    try:
        procs.append(_service(["router", "--listen", ep], out / "router.log"))
        time.sleep(0.5)
        with open_session(bus) as z:
            procs.append(_service(["pv-feed", *common], out / "pv_feed.log"))
            first = _service(agg_args, out / "aggregator.1.log")
            procs.append(first)

            # The sprayer damages and replays acks too: read them as a service would (quietly).
            guard = Inbox("soak", log=RateLimitedLog("soak", write=lambda line: None))
            guard.guard.horizon_s = float("inf")  # no clock here to judge stamps by; replays are what matter

            def on_ack(sample) -> None:
                m = guard.admit(str(sample.key_expr), sample.payload.to_bytes(), Tick)
                guard.new_window()  # the flood caps count per step: an ack is one
                if m is None:
                    return
                acks.append((m.seq, m.step))
                if m.step == kill_at and not killed.is_set():
                    os.kill(first.pid, signal.SIGKILL)
                    killed.set()

            sub = z.declare_subscriber(Keys(SITE).ack, on_ack)
            sprayer.start()
            sim = _service(["charger-sim", "--days", str(days), "--speed", "0", *([] if per_ev else ["--batch"]),
                            "--absent-step", str(ABSENT_STEP_S), "--ack-timeout", "120",
                            "--stats", str(out / "stations.json"), *common],
                           out / "charger_sim.log")
            procs.append(sim)
            while not killed.wait(1.0):
                if sim.poll() is not None or first.poll() is not None:
                    raise SystemExit(f"soak: a service ended before the kill: see {out}/*.log")
            first.wait(30)
            time.sleep(outage_s)
            second = _service(agg_args, out / "aggregator.2.log")
            procs.append(second)
            if sim.wait() != 0:
                raise SystemExit(f"soak: the stations failed: {(out / 'charger_sim.log').read_text()[-500:]}")
            if second.wait(120) != 0:
                raise SystemExit(f"soak: the aggregator failed: {(out / 'aggregator.2.log').read_text()[-500:]}")
            sub.undeclare()
    finally:
        spray = sprayer.stop()
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    wall = time.monotonic() - t0
    st = json.loads((out / "stations.json").read_text())
    agg_log = (out / "aggregator.2.log").read_text()
    m = re.search(r"aggregator: (\d+) messages accepted, rejected (\{.*\})", agg_log)
    agg_accepted, agg_rejected = (int(m.group(1)), json.loads(m.group(2))) if m else (0, {})
    db = sqlite3.connect(out / "agg" / "site.sqlite")
    rows = db.execute("SELECT day, step FROM transitions WHERE run = ?", (SITE,)).fetchall()
    db.close()
    expected, maybe = lived_transitions(acks, total, spd, spc)
    stored = {tuple(r) for r in rows}
    lived = expected | (maybe & stored)  # the killed one's last transition, if it stored it before acking
    return {
        "evs": evs, "days": days, "steps": total, "messages": "per EV" if per_ev else "columnar batches",
        "garbage_ratio": garbage, "wall_s": round(wall, 1),
        "garbage_sent": spray.sent, "real_messages_seen_by_sprayer": spray.seen,
        "aggregator_2": {"accepted": agg_accepted, "rejected": agg_rejected},
        "stations": {"accepted": st["accepted"], "rejected": st["rejected"]},
        "ack_ms": st.get("ack_ms"), "orphan_steps": st["orphan_steps"], "ack_lost": st["ack_lost"],
        "departures": st["departures"], "deadline_misses": st["deadline_misses"],
        "experience_rows": len(rows), "lived_control_steps": len(lived),
        "rows_lost": len(expected - stored), "rows_unexpected": len(stored - lived),
        "rows_duplicated": len(rows) - len(stored),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--evs", type=int, default=10_000)
    p.add_argument("--days", type=int, default=3)
    p.add_argument("--garbage", type=float, default=0.01, help="damaged messages per real one")
    p.add_argument("--kill-at", type=int, default=None, help="step whose ack triggers the kill (odd)")
    p.add_argument("--outage", type=float, default=3.0, help="seconds between the kill and the restart")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--per-ev", action="store_true", help="one status message per EV and step (not batches)")
    p.add_argument("--out", type=Path, default=None, help="keep logs and soak.json here")
    a = p.parse_args(argv)
    if a.evs < 1 or a.days < 1 or not 0 <= a.garbage <= 10:
        p.error("--evs and --days must be ≥ 1, --garbage within 0–10")
    out = a.out or Path(tempfile.mkdtemp(prefix="evfleet-soak-"))
    r = soak(a.evs, a.days, a.garbage, a.kill_at, a.outage, out, a.seed, a.per_ev)
    (out / "soak.json").write_text(json.dumps(r, indent=2) + "\n")
    nan = float("nan")
    ack = r["ack_ms"] or {}
    print(f"soak: {r['evs']} EVs, {r['days']} days ({r['steps']} steps), {r['messages']}, in {r['wall_s']} s; "
          f"logs in {out}")
    print(f"  garbage sent          {r['garbage_sent']} ({r['garbage_ratio']:.0%} of "
          f"{r['real_messages_seen_by_sprayer']} real messages seen)")
    for side in ("aggregator_2", "stations"):
        s = r[side]
        print(f"  {side:<21} accepted {s['accepted']}, rejected {sum(s['rejected'].values())} {s['rejected']}")
    print(f"  decision latency      p50 {ack.get('p50', nan):.1f} ms, p99 {ack.get('p99', nan):.1f} ms, "
          f"max {ack.get('max', nan):.1f} ms (tick out → ack in)")
    print(f"  outage                {r['orphan_steps']} steps on the fail-safe, {r['ack_lost']} of them begun with it")
    print(f"  deadline misses       {r['deadline_misses']} of {r['departures']} departures")
    print(f"  experience rows       {r['experience_rows']} = lived control steps {r['lived_control_steps']} "
          f"(lost {r['rows_lost']}, unexpected {r['rows_unexpected']}, duplicated {r['rows_duplicated']})")
    ok = r["deadline_misses"] == 0 and r["rows_lost"] == r["rows_unexpected"] == r["rows_duplicated"] == 0
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
