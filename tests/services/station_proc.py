"""A tiny standalone station for the presence tests: plain zenoh + msgpack, as a third-party wallbox would be.

    python tests/services/station_proc.py --connect tcp/127.0.0.1:PORT --site S --station wb-1 --evs 2

Declares `evfleet/<site>/alive/station/<station>`, then publishes an `EVStatus` map for each of its
EVs (`<station>-ev-<i>`) every `--every` seconds: plugged, departure an hour ahead, one `seq`
counter for the process (increasing per key). Prints `ready` once the token is declared. Runs
until SIGTERM/SIGINT (closes its session) or SIGKILL (the point of the tests).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

import msgpack
import zenoh


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--site", required=True)
    ap.add_argument("--station", required=True)
    ap.add_argument("--evs", type=int, default=2)
    ap.add_argument("--every", type=float, default=0.1)
    ap.add_argument("--retry", default=None, help="JSON for zenoh's connect/retry (reconnection backoff)")
    args = ap.parse_args(argv)

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/timeout_ms", "-1")  # wait for the router at start-up, as the services do
    if args.retry is not None:
        conf.insert_json5("connect/retry", args.retry)
    base = f"evfleet/{args.site}"
    ev_ids = [f"{args.station}-ev-{i}" for i in range(args.evs)]
    session = zenoh.open(conf)
    try:
        token = session.liveliness().declare_token(f"{base}/alive/station/{args.station}")
        print("ready", flush=True)
        seq = 0
        while not stop.is_set():
            now = time.time()
            for ev in ev_ids:
                session.put(f"{base}/ev/{ev}/status", msgpack.packb({
                    "v": 1, "seq": seq, "time": now, "ev_id": ev, "station_id": args.station,
                    "plugged": True, "departure": now + 3600, "energy_needed_kwh": 10.0,
                    "energy_to_full_kwh": 12.0, "power_kw": 0.0, "max_power_kw": 7.0, "soc": None,
                }), congestion_control=zenoh.CongestionControl.BLOCK)
                seq += 1
            stop.wait(args.every)
        token.undeclare()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
