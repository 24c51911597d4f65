"""The wire contract stands alone: plain zenoh + msgpack, knowing only the JSON Schema and the keys.

A station written here without any evfleet import on its hot path publishes its EV's status and
the clock ticks; it gets commands from the real aggregator, and a plain subscriber reads the
statuses and the telemetry. Every message is checked against the exported schema.
"""

from __future__ import annotations

import json
import queue
import threading

import msgpack
import pytest
import zenoh

from tests.conftest import plain_session

pytestmark = pytest.mark.slow

SITE = "contract"
JSON_TYPES = {"string": str, "boolean": bool, "integer": int, "number": (int, float), "object": dict,
              "array": list, "null": type(None)}


def conforms(msg: dict, schema: dict) -> None:
    """A small structural check: required fields, no unknown ones, JSON types as the schema says."""
    props = schema["properties"]
    assert set(schema.get("required", [])) <= set(msg), (schema["title"], msg)
    assert set(msg) <= set(props), (schema["title"], set(msg) - set(props))
    for name, value in msg.items():
        spec = props[name]
        options = spec.get("anyOf", [spec])
        kinds = tuple(t for o in options if "type" in o for t in (JSON_TYPES[o["type"]],))
        if kinds:
            assert isinstance(value, kinds), (name, value, kinds)


def test_plain_station_and_subscriber(tmp_path):
    from common.control.registry import make_policy
    from common.model.config import Case, Config
    from common.sim.simulator import simulated_daily_kwh
    from common.wire.bus import BusConfig, free_port, open_session, router_config
    from common.wire.schema import write_schemas
    from services.aggregator.service import AggregatorOptions, run_aggregator

    write_schemas(tmp_path)
    schema = {p.name.split(".")[0]: json.loads(p.read_text()) for p in tmp_path.glob("*.schema.json")}
    ep = f"tcp/127.0.0.1:{free_port()}"
    config = Config()
    epoch = config.time.local_epoch().timestamp()
    result: dict = {}

    with open_session(router_config(ep)):
        agg = threading.Thread(target=lambda: result.setdefault("r", run_aggregator(
            config, BusConfig(connect=(ep,), site=SITE), Case.load, make_policy("uncontrolled"),
            AggregatorOptions(start_timeout_s=30, step_timeout_s=30, expected_daily_kwh=simulated_daily_kwh(config)))),
            daemon=True)
        agg.start()
        got: dict[str, queue.Queue] = {k: queue.Queue() for k in ("cmd", "tel", "status", "ack", "alive")}

        def into(name):
            return lambda s: got[name].put(msgpack.unpackb(s.payload.to_bytes()))

        with plain_session(ep) as z:
            subs = [
                z.declare_subscriber(f"evfleet/{SITE}/cmd/gw-ev-1", into("cmd")),
                z.declare_subscriber(f"evfleet/{SITE}/telemetry", into("tel")),
                z.declare_subscriber(f"evfleet/{SITE}/ev/*/status", into("status")),
                z.declare_subscriber(f"evfleet/{SITE}/clock/ack", into("ack")),
            ]
            alive = z.liveliness().declare_subscriber(
                f"evfleet/{SITE}/alive/aggregator", lambda s: got["alive"].put(1), history=True)
            got["alive"].get(timeout=30)
            block = zenoh.CongestionControl.BLOCK

            def status(step: int, power: float) -> dict:
                return {"v": 1, "seq": step, "time": epoch + 600 * step, "ev_id": "gw-ev-1",
                        "station_id": "wallbox-7", "plugged": True, "departure": epoch + 8 * 3600,
                        "energy_needed_kwh": 10.0, "energy_to_full_kwh": 12.0, "power_kw": power,
                        "max_power_kw": 5.0, "soc": None}

            for step in range(3):
                st = status(step, 0.0 if step == 0 else 5.0)
                conforms(st, schema["ev_status"])
                z.put(f"evfleet/{SITE}/ev/gw-ev-1/status", msgpack.packb(st), congestion_control=block)
                tick = {"v": 1, "seq": 100 + step, "time": epoch + 600 * step, "step": step, "end": step == 2,
                        "statuses": 1}
                conforms(tick, schema["tick"])
                z.put(f"evfleet/{SITE}/clock", msgpack.packb(tick), congestion_control=block)
                ack = got["ack"].get(timeout=30)
                conforms(ack, schema["tick"])
                assert ack["step"] == step
                if step == 0:  # a control step: every plugged EV gets a command (step 1 is mid-control-step)
                    cmd = got["cmd"].get(timeout=30)
                    conforms(cmd, schema["charge_command"])
                    assert cmd["ev_id"] == "gw-ev-1" and cmd["power_kw"] == 5.0  # uncontrolled: charge
                    assert cmd["valid_until"] > epoch + 600 * step
            tel = got["tel"].get(timeout=30)
            conforms(tel, schema["telemetry"])
            assert tel["step"] == 0 and tel["fleet_kw"] == 5.0 and tel["action"] == 1
            seen = got["status"].get(timeout=30)
            conforms(seen, schema["ev_status"])
            alive.undeclare()
            for s in subs:
                s.undeclare()
        agg.join(30)
    assert not agg.is_alive()
    assert "r" in result
