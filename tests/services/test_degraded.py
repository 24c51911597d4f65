"""Degraded inputs (issue 6 item 4): a PV feed that goes silent, a model the aggregator cannot use.

Neither is a crash: the PV value is held for `PV_HOLD_MIN`, then taken as 0 kW; a missing, corrupt
or other-case model means the greedy fallback. Both are said in the log and in every telemetry
message (`Telemetry.flags`).
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import msgpack
import pytest

from common.control.registry import make_policy
from common.learn.fqi import FittedQIteration
from common.learn.training import train
from common.model.config import Case, Config
from common.wire.bus import BusConfig, Keys, free_port, open_session
from common.wire.messages import PVSample
from services.aggregator.core import AggregatorCore
from services.aggregator.pv_hold import PV_HOLD_MIN
from tests.conftest import kill_all, start_service


def _sample(k: int, core: AggregatorCore, kw: float) -> PVSample:
    return PVSample(seq=k, time=core.clock.step_epoch(k), feed_id="site", power_kw=kw, interval_s=600.0,
                    weather_class=3, observed_class=3)


def test_a_silent_pv_feed_is_held_then_zero_and_flagged():
    core = AggregatorCore(Config().with_fleet_size(4), Case.pv, make_policy("greedy"), None)
    core.on_pv(_sample(10, core, 40.0))
    assert core._pv_at(10).power_kw == 40.0 and "pv" not in core.flags
    hold_steps = int(PV_HOLD_MIN // core.step_min)
    held = core._pv_at(10 + hold_steps)
    assert held.power_kw == 40.0 and held.time == core.clock.step_epoch(10 + hold_steps)
    assert "holding 40.0 kW" in core.flags["pv"]
    assert core._pv_at(11 + hold_steps).power_kw == 0.0 and "0 kW" in core.flags["pv"]
    core.on_pv(_sample(30, core, 12.0))
    assert core._pv_at(30).power_kw == 12.0 and "pv" not in core.flags  # back: the flag clears


def test_live_pv_is_held_then_zero():
    core = AggregatorCore(Config().with_fleet_size(4), Case.pv, make_policy("greedy"), None)
    assert core._live_pv_kw(1000.0) == 0.0 and "no PV sample" in core.flags["pv"]
    s = PVSample(seq=1, time=1000.0, feed_id="site", power_kw=25.0, interval_s=600.0)
    core.on_pv_live(s)
    assert core._live_pv_kw(1000.0 + 1200) == 25.0 and "pv" not in core.flags  # due, not late
    assert core._live_pv_kw(1000.0 + 1200 + 30 * 60) == 25.0 and "holding" in core.flags["pv"]
    assert core._live_pv_kw(1000.0 + 1200 + (PV_HOLD_MIN + 1) * 60) == 0.0 and "0 kW" in core.flags["pv"]


def test_lockstep_and_live_hold_pv_by_one_rule():
    """The same silence gives the same power and the same flag in both loops (`pv_hold.held_pv_kw`)."""
    for silent in (30, PV_HOLD_MIN + 10):
        lock = AggregatorCore(Config().with_fleet_size(4), Case.pv, make_policy("greedy"), None)
        lock.on_pv(_sample(10, lock, 40.0))
        lock._pv_at(10)
        lock_kw = lock._pv_at(10 + int(silent // lock.step_min)).power_kw
        live = AggregatorCore(Config().with_fleet_size(4), Case.pv, make_policy("greedy"), None)
        live.on_pv_live(PVSample(seq=1, time=1000.0, feed_id="site", power_kw=40.0, interval_s=600.0))
        live_kw = live._live_pv_kw(1000.0 + 1200 + silent * 60)
        assert (lock_kw, lock.flags["pv"]) == (live_kw, live.flags["pv"]), silent


def _run(tmp_path: Path, agg_args: list[str], case: str, kill_pv_at: int | None = None,
         days: int = 1) -> tuple[list[dict], int]:
    """Router, aggregator, PV feed and stations as processes; returns (telemetry seen, aggregator exit code)."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    site = "degraded"
    common = ["--site", site, "--connect", ep, "--evs", "30", "--seed", "2"]
    tel: list[dict] = []
    procs: list[subprocess.Popen] = []
    try:
        procs.append(start_service("router", "--listen", ep, log=tmp_path / "router.log"))
        time.sleep(0.5)
        with open_session(BusConfig(site=site, connect=(ep,))) as z:
            pv = start_service("pv-feed", *common, log=tmp_path / "pv.log")
            procs.append(pv)
            killed = threading.Event()

            def on_ack(sample) -> None:
                step = msgpack.unpackb(sample.payload.to_bytes())["step"]
                if kill_pv_at is not None and step == kill_pv_at and not killed.is_set():
                    os.kill(pv.pid, signal.SIGKILL)
                    killed.set()

            subs = [z.declare_subscriber(Keys(site).ack, on_ack),
                    z.declare_subscriber(Keys(site).telemetry,
                                         lambda s: tel.append(msgpack.unpackb(s.payload.to_bytes())))]
            agg = start_service("aggregator", "--case", case, *agg_args, *common, log=tmp_path / "agg.log")
            procs.append(agg)
            sim = start_service("charger-sim", "--days", str(days), "--speed", "60000", *common,
                                log=tmp_path / "sim.log")
            procs.append(sim)
            assert sim.wait(120) == 0, (tmp_path / "sim.log").read_text() + (tmp_path / "agg.log").read_text()
            code = agg.wait(60)
            for s in subs:
                s.undeclare()
    finally:
        kill_all(procs)
    return tel, code


@pytest.mark.slow
def test_pv_feed_killed_mid_run_the_aggregator_holds_then_zeroes_and_finishes(tmp_path):
    kill_at = 60
    tel, code = _run(tmp_path, ["--policy", "greedy", "--out", str(tmp_path / "out")], "pv", kill_pv_at=kill_at)
    assert code == 0, (tmp_path / "agg.log").read_text()
    assert (tmp_path / "out" / "summary.json").exists()
    steps = {t["step"]: t for t in tel}
    assert len(steps) >= 140  # it kept deciding to the end of the day (a few telemetry may be dropped)
    assert all("pv" not in steps[k]["flags"] for k in range(kill_at - 5, kill_at - 1) if k in steps)
    flagged = [t["flags"]["pv"] for t in tel if "pv" in t["flags"]]
    assert any("holding" in f for f in flagged) and any(f.endswith("0 kW") for f in flagged)
    late = [t for t in tel if t["step"] > kill_at + 2 + PV_HOLD_MIN // 10]
    assert late and all(t["pv_kw"] == 0.0 for t in late)


@pytest.fixture(scope="module")
def ramp_model(tmp_path_factory) -> Path:
    cfg = Config(seed=2).with_fleet_size(12)
    result = train(cfg, Case.ramp, 1, FittedQIteration(n_estimators=3, n_iterations=2, random_state=0))
    path = tmp_path_factory.mktemp("m") / "ramp.npz"
    result.model.save(path)
    return path


@pytest.mark.slow
@pytest.mark.parametrize("which", ["missing", "corrupt", "other_case"])
def test_an_unusable_model_starts_the_greedy_fallback_and_says_so(which, ramp_model, tmp_path):
    path = {"missing": tmp_path / "nope.npz", "corrupt": tmp_path / "corrupt.npz", "other_case": ramp_model}[which]
    if which == "corrupt":
        path.write_bytes(os.urandom(2000))
    tel, code = _run(tmp_path, ["--model", str(path)], "load")
    assert code == 0, (tmp_path / "agg.log").read_text()
    log = (tmp_path / "agg.log").read_text()
    assert "greedy fallback" in log and "Traceback" not in log
    assert tel and all(t["policy"] == "greedy" and "greedy fallback" in t["flags"]["policy"] for t in tel)
