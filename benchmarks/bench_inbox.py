"""Receiving one message per EV (issue 16 part 7): 10,000 `EVStatus` samples through a router into an `Inbox`,
three ways, in one run.

    python benchmarks/bench_inbox.py [--evs 10000] [--repeat 3]

A router and a publisher run as processes; the publisher puts `--evs` per-EV statuses (a simulated station's
field maps) once per round, and this process takes them into an `Inbox` as the aggregator's loop does, until it
has them all:

- callback: zenoh hands each sample to Python on its callback thread, admitted there (decode, order, flood) and
  queued for the loop — the path before this round;
- channel: the samples wait in a zenoh FIFO channel until the loop drains it and admits them one by one;
- channel + rows: drained the same way, and a round's statuses checked together as columns (`StatusRows`).

Prints per mode: the wall time from asking for a round to its last status got (p50 over rounds; the publisher's
sending is in it, the same for every mode), the process CPU time over the same span per
status, and both as a ratio to the callback path (ratios of one run on one machine: the figures to compare).
Then the CPU an idle loop spends looking at two empty channels (a site whose gateways send columnar batches),
looking every 2 ms always against backing off once they have been quiet for `BULK_QUIET_S`.
"""

from __future__ import annotations

import argparse
import contextlib
import queue
import resource
import subprocess
import sys
import textwrap
import time

import numpy as np

from common.wire import bus
from common.wire.bus import BusConfig, Inbox, free_port, open_session, subscribe
from common.wire.messages import EVStatus
from services.runner import router_command

KEY = "evfleet/bench/ev/*/status"

PUBLISHER = textwrap.dedent("""
    import sys, time
    from common.wire.bus import BusConfig, Keys, open_session, put
    from common.wire.messages import pack
    ep, n, rounds = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    keys = Keys("bench")
    with open_session(BusConfig(site="bench", connect=(ep,))) as z:
        for r in range(rounds):
            sys.stdin.readline()  # the receiver is ready for a round
            t = 600.0 * (r + 1)
            for i in range(n):
                ev = f"ev-{i:05d}"
                put(z, keys.status(ev), pack({
                    "v": 1, "seq": r * n + i, "time": t, "ev_id": ev, "station_id": "home-" + ev, "plugged": True,
                    "departure": t + 3600.0, "energy_needed_kwh": 10.0, "energy_to_full_kwh": 30.0, "power_kw": 3.7,
                    "max_power_kw": 3.7, "min_power_kw": 0.0, "modulating": False, "soc": 0.5}))
        time.sleep(1.0)
""")


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def run(ep: str, mode: str, n: int, rounds: int) -> tuple[float, float]:
    """(p50 wall s from asking for a round to its last status, CPU µs per status) of one mode."""
    pub = subprocess.Popen([sys.executable, "-c", PUBLISHER, ep, str(n), str(rounds)], stdin=subprocess.PIPE,
                           text=True)
    walls, cpus = [], []
    try:
        with open_session(BusConfig(site="bench", connect=(ep,))) as z:
            inbox = Inbox("bench", rows=mode == "channel + rows")
            sub = subscribe(z, KEY, inbox, EVStatus, "status", bulk=mode != "callback")
            time.sleep(0.5)  # the subscription reaches the router
            for _ in range(rounds):
                inbox.new_window()
                # From the request on, not from the first status got: a drain admits thousands at once, and
                # timing from its return would leave the first drain's work out.
                got, t0, c0 = 0, time.perf_counter(), _cpu()
                pub.stdin.write("go\n")  # type: ignore[union-attr]
                pub.stdin.flush()  # type: ignore[union-attr]
                while got < n:
                    try:
                        tag, _, msg = inbox.get(timeout=30.0)
                    except queue.Empty:
                        raise SystemExit(f"{mode}: {got} of {n} statuses in 30 s") from None
                    got += len(msg) if tag.endswith("_rows") else 1  # type: ignore[arg-type]
                walls.append(time.perf_counter() - t0)
                cpus.append((_cpu() - c0) / n * 1e6)
            sub.undeclare()
    finally:
        pub.wait(timeout=60)
    return float(np.median(walls)), float(np.median(cpus))


def idle(ep: str, seconds: float) -> float:
    """% of a core an inbox's loop uses waiting on two empty per-EV channels for `seconds`."""
    with open_session(BusConfig(site="bench", connect=(ep,))) as z:
        inbox = Inbox("bench")
        subs = [subscribe(z, KEY, inbox, EVStatus, "status", bulk=True),
                subscribe(z, KEY.replace("status", "command"), inbox, EVStatus, "command", bulk=True)]
        time.sleep(0.5)
        c0, t0 = _cpu(), time.monotonic()
        while time.monotonic() - t0 < seconds:
            with contextlib.suppress(queue.Empty):
                inbox.get(timeout=1.0)
        used = 100.0 * (_cpu() - c0) / (time.monotonic() - t0)
        for sub in subs:
            sub.undeclare()
    return used


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--evs", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=3, help="rounds per mode")
    ap.add_argument("--idle-s", type=float, default=10.0, help="seconds of each idle measurement")
    args = ap.parse_args()
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(router_command(ep),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.5)
        print(f"{args.evs:,} per-EV statuses a round, {args.repeat} rounds per mode")
        print(f"{'mode':<16} {'wall p50 s':>10} {'CPU µs/status':>14} {'wall ×':>7} {'CPU ×':>6}")
        base = None
        for mode in ("callback", "channel", "channel + rows"):
            wall, cpu = run(ep, mode, args.evs, args.repeat)
            base = base or (wall, cpu)
            print(f"{mode:<16} {wall:>10.3f} {cpu:>14.1f} {wall / base[0]:>7.2f} {cpu / base[1]:>6.2f}")
        idle_poll = bus.BULK_POLL_IDLE_S
        bus.BULK_POLL_IDLE_S = bus.BULK_POLL_S  # every 2 ms even when quiet, as before the back-off
        always = idle(ep, args.idle_s)
        bus.BULK_POLL_IDLE_S = idle_poll
        backoff = idle(ep, args.idle_s)
        print(f"\nidle loop, two empty channels, {args.idle_s:.0f} s: looking every {bus.BULK_POLL_S * 1e3:.0f} ms "
              f"{always:.2f} % of a core, every {idle_poll * 1e3:.0f} ms once quiet for {bus.BULK_QUIET_S:.0f} s "
              f"{backoff:.2f} % ({backoff / always:.2f}×)")
    finally:
        router.terminate()
        router.wait(timeout=10)


if __name__ == "__main__":
    main()
