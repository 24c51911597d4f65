"""Sending one message per EV (issue 16 part 7): `session.put` on a key string against a declared publisher per EV.

    python benchmarks/bench_put.py [--evs 10000] [--repeat 3]

Why the per-EV statuses and commands keep `common.wire.bus.put` (`session.put` on the key) although a declared
publisher puts faster: a router and a subscriber (a zenoh FIFO channel drained in a thread of this process, as the
stations and the aggregator receive them) take `--evs` messages a round, sent either way. Prints the wall time
and the process CPU per message of each (p50 over rounds, their ratio), and what it costs to declare the
publishers, per thousand: zenoh's declaration cost grows with the publishers already declared, which is what rules
them out for a fleet that grows to many thousands of keys.
"""

from __future__ import annotations

import argparse
import subprocess
import threading
import time

import numpy as np
import zenoh

from common.wire.bus import BusConfig, free_port, open_session, put
from services.runner import router_command

KEY = "evfleet/bench/ev/{}/command"
PAYLOAD = b"\x87" + b"x" * 119  # a command's size; the subscriber does not decode it


def _round(send, sub: zenoh.Subscriber, n: int) -> tuple[float, float]:
    """(wall s, CPU µs per message) of sending n messages and receiving them all."""
    def drain() -> None:
        for _ in range(n):
            sub.recv()

    th = threading.Thread(target=drain)
    th.start()
    c0, t0 = time.process_time(), time.perf_counter()
    send()
    th.join()
    return time.perf_counter() - t0, (time.process_time() - c0) / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--evs", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=3, help="rounds per way")
    args = ap.parse_args()
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(router_command(ep),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.5)
        with (open_session(BusConfig(site="bench", connect=(ep,))) as zs,
              open_session(BusConfig(site="bench", connect=(ep,))) as zp):
            sub = zs.declare_subscriber(KEY.format("*"), zenoh.handlers.FifoChannel(4 * args.evs))
            time.sleep(0.5)  # the subscription reaches the router
            keys = [KEY.format(f"ev-{i:05d}") for i in range(args.evs)]
            per_k, pubs = [], []
            for start in range(0, args.evs, 1000):
                t0 = time.perf_counter()
                pubs += [zp.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                         for k in keys[start:start + 1000]]
                per_k.append(time.perf_counter() - t0)
            ways = {"session.put": lambda: [put(zp, k, PAYLOAD) for k in keys],
                    "publisher": lambda: [p.put(PAYLOAD) for p in pubs]}
            got: dict[str, list[tuple[float, float]]] = {w: [] for w in ways}
            for _ in range(args.repeat):  # interleaved, so a slow moment of the host hits both
                for way, send in ways.items():
                    got[way].append(_round(send, sub, args.evs))
            for p in pubs:
                p.undeclare()
            sub.undeclare()
    finally:
        router.terminate()
        router.wait(timeout=10)
    print(f"{args.evs:,} per-EV messages a round, {args.repeat} rounds per way")
    print(f"{'way':<12} {'wall p50 s':>10} {'CPU µs/msg':>11} {'CPU ×':>6}")
    base = None
    for way, rounds in got.items():
        wall, cpu = (float(np.median([r[i] for r in rounds])) for i in (0, 1))
        base = base or cpu
        print(f"{way:<12} {wall:>10.3f} {cpu:>11.2f} {cpu / base:>6.2f}")
    print(f"\ndeclaring {args.evs:,} publishers: {sum(per_k):.2f} s; per thousand, first {per_k[0]:.2f} s, "
          f"last {per_k[-1]:.2f} s ({per_k[-1] / per_k[0]:.1f}×)")


if __name__ == "__main__":
    main()
