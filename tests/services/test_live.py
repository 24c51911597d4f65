"""`--live`: the aggregator on the wall clock, with a plain-zenoh station publishing whenever it likes.

The control period is injected (0.3 s instead of 20 min); a command is valid for 1.25 periods
(a control step plus half a simulation step, scaled), after which the station charges at full power.
"""

from __future__ import annotations

import queue
import threading
import time

import msgpack
import pytest
import zenoh

from tests.conftest import plain_session

SITE = "live"
PERIOD = 0.3


@pytest.mark.slow
def test_live_loop_commands_a_plain_station_and_commands_expire():
    from common.control.registry import make_policy
    from common.model.config import Case, Config
    from common.wire.bus import BusConfig, free_port, open_session, router_config
    from services.aggregator.live import LiveOptions, run_live

    ep = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    result: dict = {}
    with open_session(router_config(ep)):
        opts = LiveOptions(period_s=PERIOD, stop=stop)
        agg = threading.Thread(target=lambda: result.setdefault("steps", run_live(
            Config(), BusConfig(connect=(ep,), site=SITE), Case.load, make_policy("latest"), opts)), daemon=True)
        got: dict[str, queue.Queue] = {k: queue.Queue() for k in ("cmd", "tel", "alive")}

        def into(name):
            return lambda s: got[name].put(msgpack.unpackb(s.payload.to_bytes()))

        try:
            with plain_session(ep) as z:
                subs = [z.declare_subscriber(f"evfleet/{SITE}/cmd/wb-ev-1", into("cmd")),
                        z.declare_subscriber(f"evfleet/{SITE}/telemetry", into("tel"))]
                alive = z.liveliness().declare_subscriber(
                    f"evfleet/{SITE}/alive/aggregator", lambda s: got["alive"].put(1), history=True)
                agg.start()
                got["alive"].get(timeout=30)
                station_stop = threading.Event()

                def station() -> None:  # a wallbox: publishes on its own schedule (every 0.1 s), not on a tick
                    seq = 0
                    while not station_stop.is_set():
                        now = time.time()
                        z.put(f"evfleet/{SITE}/ev/wb-ev-1/status", msgpack.packb({
                            "v": 1, "seq": seq, "time": now, "ev_id": "wb-ev-1", "station_id": "wallbox-7",
                            "plugged": True, "departure": now + 8 * 3600, "energy_needed_kwh": 10.0,
                            "energy_to_full_kwh": 12.0, "power_kw": 0.0, "max_power_kw": 5.0, "soc": None,
                        }), congestion_control=zenoh.CongestionControl.BLOCK)
                        seq += 1
                        station_stop.wait(0.1)

                pub = threading.Thread(target=station, daemon=True)
                pub.start()
                try:
                    cmd = got["cmd"].get(timeout=30)  # at once: an arrival between two decisions
                    assert cmd["ev_id"] == "wb-ev-1"
                    assert cmd["power_kw"] == 0.0 and cmd["forced"] is False  # `latest`, 8 h of slack: idle
                    assert cmd["valid_until"] - cmd["time"] == pytest.approx(1.25 * PERIOD)
                    tel = got["tel"].get(timeout=30)
                    while tel["n_plugged"] < 1:
                        tel = got["tel"].get(timeout=30)
                    assert tel["n_min"] == 0 and tel["n_max"] == 1 and tel["action"] == 0
                    assert tel["reference_kw"] is not None and tel["policy"] == "latest"
                    assert tel["flags"]["reference"].startswith("no purchased curve")  # none was given
                    got["cmd"].get(timeout=30)  # commands keep coming every period
                    got["tel"].get(timeout=30)
                finally:
                    stop.set()
                    agg.join(30)
                    station_stop.set()
                    pub.join(10)
                # The aggregator is gone: the station's last command lapses and it falls back to full power.
                last = cmd
                while not got["cmd"].empty():
                    last = got["cmd"].get_nowait()
                charge_kw = 5.0 if time.time() >= last["valid_until"] else last["power_kw"]
                if charge_kw != 5.0:
                    time.sleep(max(0.0, last["valid_until"] - time.time()) + 0.05)
                    charge_kw = 5.0 if time.time() >= last["valid_until"] else last["power_kw"]
                assert charge_kw == 5.0
                alive.undeclare()
                for s in subs:
                    s.undeclare()
        finally:
            stop.set()
            agg.join(30)
    assert not agg.is_alive() and result["steps"] >= 2


def test_control_live_without_a_tick_or_a_forecast():
    """The live step on its own: latest statuses in, a command per plugged EV, PV case without a feed yet."""
    from common.control.registry import make_policy
    from common.model.config import Case, Config
    from common.wire.messages import EVStatus, PVSample
    from services.aggregator.core import LIVE_DEFAULT_CLASS, AggregatorCore

    core = AggregatorCore(Config(), Case.pv, make_policy("uncontrolled"), None)
    now = time.time()
    for i, power in enumerate([0.0, 5.0]):
        core.on_status(EVStatus(seq=i, time=now, ev_id=f"ev-{i}", station_id="s", plugged=True,
                                departure=now + 3600 * (i + 1), energy_needed_kwh=4.0, energy_to_full_kwh=6.0,
                                power_kw=power, max_power_kw=5.0))
    out = core.control_live(now, validity_s=90.0)
    assert core.control.forecast_class == LIVE_DEFAULT_CLASS
    assert sorted((c.ev_id, c.power_kw, c.valid_until - c.time) for _, c in out.commands) == [
        ("ev-0", 5.0, 90.0), ("ev-1", 5.0, 90.0)]
    assert out.telemetry.fleet_kw == 5.0 and out.telemetry.n_plugged == 2 and out.telemetry.pv_kw == 0.0
    core.on_pv_live(PVSample(seq=0, time=now - 600, feed_id="site", power_kw=3.0, interval_s=600, weather_class=3))
    out = core.control_live(now + 60, validity_s=90.0)  # no new status: the latest ones stand
    assert core.control.forecast_class == 3 and out.telemetry.pv_kw == 3.0 and out.telemetry.fleet_kw == 5.0
    assert len(out.commands) == 2


def test_the_closed_loops_flags_reach_the_view_the_commands_and_telemetry():
    """A gateway batch with `not_following` / `not_drawing`: the aggregator commands around the fixed load and
    names the stations in telemetry; the next batch without the columns clears them."""
    import numpy as np

    from common.control.registry import make_policy
    from common.model.config import Case, Config
    from common.wire.columns import EVStatusColumns, f64_bytes, u8_bytes
    from common.wire.messages import ReferenceSchedule
    from services.aggregator.core import AggregatorCore

    core = AggregatorCore(Config(), Case.load, make_policy("greedy"), None)
    now = time.time()
    core.on_reference(ReferenceSchedule(seq=1, time=now, start=now - 3600, step_s=600, values_kw=[16.0] * 24))

    def batch(seq: int, **flags: list[int]) -> EVStatusColumns:
        return EVStatusColumns(
            seq=seq, time=now, gateway_id="gw", ev_id=["a", "b", "c"], station_id=["CP-1", "CP-2", "CP-3"],
            plugged=u8_bytes(np.ones(3)), departure=f64_bytes(now + np.array([3.0, 5.0, 7.0]) * 3600),
            energy_needed_kwh=f64_bytes(np.full(3, 20.0)), energy_to_full_kwh=f64_bytes(np.full(3, 40.0)),
            power_kw=f64_bytes(np.array([0.0, 0.0, 11.0])), max_power_kw=f64_bytes(np.full(3, 11.0)),
            min_power_kw=f64_bytes(np.full(3, 4.1)), modulating=u8_bytes(np.ones(3)), soc=f64_bytes(np.full(3, 0.5)),
            **{k: u8_bytes(np.array(v)) for k, v in flags.items()})

    core.on_status_columns(batch(1, not_following=[0, 0, 1], not_drawing=[0, 1, 0]))
    out = core.control_live(now, validity_s=90.0)
    (cols,) = out.columns
    kw = dict(zip(cols["ev_id"], np.frombuffer(cols["power_kw"]).tolist(), strict=True))
    # 16 kW bought, 11 drawn regardless: a takes the 5 left (to float noise: the curve is read on the site's grid
    # from a wall-clock `now`, and at some instants the 16 kW comes back as 16.000000000000007)
    assert kw == pytest.approx({"a": 5.0, "b": 0.0, "c": 0.0}, abs=1e-9)
    t = out.telemetry
    assert (t.not_following, t.not_drawing, t.fixed_kw, t.n_max) == (["CP-3"], ["CP-2"], 11.0, 1)
    assert t.band_min_kw == 11.0 and t.band_max_kw == 22.0
    core.on_status_columns(batch(2))
    t = core.control_live(now + 60, validity_s=90.0).telemetry
    assert (t.not_following, t.not_drawing, t.fixed_kw, t.n_max) == ([], [], 0.0, 3)
