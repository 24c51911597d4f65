"""A minimal station gateway for evfleet in plain zenoh + msgpack (docs/gateways.md): no evfleet code.

One modulating 11 kW wallbox with one EV. Every --period seconds it publishes the EV's status, charges
at the aggregator's kW limit until the command's `valid_until` (after it: full power, the fail-safe),
answers queries on its status key with its latest status, and holds its liveliness token.
    python examples/minimal_gateway.py --connect tcp/127.0.0.1:7447 --site demo
"""
import argparse
import json
import threading
import time

import msgpack
import zenoh

ap = argparse.ArgumentParser()
for name, default in (("connect", "tcp/127.0.0.1:7447"), ("site", "demo"), ("ev", "ev-1"), ("station", "wb-1")):
    ap.add_argument(f"--{name}", default=default)
ap.add_argument("--period", type=float, default=5.0)
ap.add_argument("--seconds", type=float, default=3600.0)
a = ap.parse_args()
MAX_KW, MIN_KW = 11.0, 4.1  # 16 A on three phases; IEC 61851's minimum is 6 A
base, seq, lock = f"evfleet/{a.site}", 0, threading.Lock()
key = f"{base}/ev/{a.ev}/status"
ev = {"need": 12.0, "room": 30.0, "kw": 0.0, "departure": time.time() + 8 * 3600}  # kWh, kWh, kW, epoch s
cmd = {"kw": MAX_KW, "until": 0.0}  # no command yet: the fail-safe


def on_command(sample: zenoh.Sample) -> None:
    c = msgpack.unpackb(sample.payload.to_bytes())
    if c.get("v") == 1 and c.get("ev_id") == a.ev:
        with lock:
            cmd.update(kw=float(c["power_kw"]), until=float(c["valid_until"]))
        print(f"command {c['power_kw']:.2f} kW until {c['valid_until']:.0f}", flush=True)


def status(now: float) -> bytes:
    global seq
    seq += 1  # per key, increasing
    return msgpack.packb({"v": 1, "seq": seq, "time": now, "ev_id": a.ev, "station_id": a.station, "plugged": True,
                          "departure": ev["departure"], "energy_needed_kwh": ev["need"],
                          "energy_to_full_kwh": ev["room"], "power_kw": ev["kw"], "max_power_kw": MAX_KW,
                          "min_power_kw": MIN_KW, "modulating": True, "soc": None})


conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([a.connect]))
conf.insert_json5("scouting/multicast/enabled", "false")
z = zenoh.open(conf)
try:
    last = [status(time.time())]
    z.declare_subscriber(f"{base}/cmd/{a.ev}", on_command)
    z.declare_queryable(key, lambda q: q.reply(key, last[0]))  # a restarted aggregator asks here
    token = z.liveliness().declare_token(f"{base}/alive/station/{a.station}")
    end = time.time() + a.seconds
    while (now := time.time()) < end:
        z.put(key, last[0], congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(a.period)
        with lock:  # the limit of the interval just metered: the command, or full power once it expired
            limit = cmd["kw"] if now < cmd["until"] else MAX_KW
        ev["kw"] = 0.0 if limit <= 0 or ev["room"] <= 0 else min(max(limit, MIN_KW), MAX_KW)
        kwh = min(ev["kw"] * a.period / 3600.0, ev["room"])
        ev["room"], ev["need"] = ev["room"] - kwh, max(0.0, ev["need"] - kwh)
        last[0] = status(time.time())
finally:
    z.close()
