"""`evfleet up --stations ocpp|ocpp16`: the simulated fleet as OCPP 2.0.1 or 1.6J stations behind `evfleet
ocpp-gateway`, in lockstep, writes the very files of `evfleet simulate` (byte for byte), and every profile the gateway
sent was one a conformant station accepts; with A-only, non-following and non-drawing stations the closed loop
flags them and no A-only station is sent W."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.sim.results import write_summary, write_trace
from common.sim.simulator import simulate

pytestmark = pytest.mark.slow


def up(tmp_path, stations: str, *more: str, evs: int = 12) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services", "up", "--stations", stations, "--case", "load", "--policy", "greedy",
         "--days", "1", "--seed", "5", "--evs", str(evs), "--speed", "0", "--out", str(tmp_path / "up"), *more],
        capture_output=True, text=True, timeout=240,
    )


@pytest.mark.parametrize("stations", ["ocpp", "ocpp16"])
def test_up_over_ocpp_equals_simulate(tmp_path, stations):
    days, seed, evs, case = 1, 5, 10, Case.load  # 20 stations: each command is a profile (680 in the day)
    out = tmp_path / "up"
    proc = subprocess.run(
        [sys.executable, "-m", "services", "up", "--stations", stations, "--case", case.value, "--policy", "greedy",
         "--days", str(days), "--seed", str(seed), "--evs", str(evs), "--speed", "0", "--out", str(out)],
        capture_output=True, text=True, timeout=240,
    )
    assert proc.returncode == 0, proc.stderr + proc.stdout
    config = Config().with_overrides(seed=seed, case=case.value).with_fleet_size(evs)
    ref = simulate(config, make_policy("greedy"), days, case)
    write_summary(ref, config, tmp_path / "summary.json")
    write_trace(ref, tmp_path / "trace.csv")
    assert (out / "trace.csv").read_text() == (tmp_path / "trace.csv").read_text()
    assert (out / "summary.json").read_text() == (tmp_path / "summary.json").read_text()
    assert sorted(p.name for p in out.iterdir()) == ["logs", "power_last_day.png", "site.sqlite", "summary.json",
                                                     "trace.csv"]  # site.sqlite: the aggregator's own history
    stats = json.loads((out / "logs" / "ocpp_gateway_stats.json").read_text())
    # Every command became a profile the simulated (conformant) stations accepted, or an unchanged one not sent.
    assert stats["profiles_failed"] == {} and stats["rejected"] == {}
    assert stats["profiles_sent"] + stats["profiles_unchanged"] == stats["commands"] > 0
    assert stats["evs"] == evs and stats["batches"] == days * 144 + 1
    assert stats["stations"] == {"2.0.1": 2 * evs if stations == "ocpp" else 0, "1.6": 2 * evs if stations ==
                                 "ocpp16" else 0} and stats["flagged"] == {} and stats["station_refusals"] == {}
    sim_log = (out / "logs" / "charger_sim.log").read_text()
    assert "0 without an aggregator" in sim_log and "rejected {}" in sim_log


def test_misbehaving_16_stations_are_flagged_and_a_only_ones_never_get_w(tmp_path):
    # 12 EVs: the first 6 A-only, the last 2 not following, the 2 before them not drawing, 2 as they should.
    proc = up(tmp_path, "ocpp16", "--a-only", "6", "--not-following", "2", "--not-drawing", "2")
    assert proc.returncode == 0, proc.stderr + proc.stdout
    logs = tmp_path / "up" / "logs"
    gw = json.loads((logs / "ocpp_gateway_stats.json").read_text())
    sim = json.loads((logs / "charger_sim_stats.json").read_text())
    assert sim["misfits"]["not_following"] == ["ev-00010", "ev-00011"] and len(sim["misfits"]["a_only"]) == 6
    # The simulated 1.6 charge points refuse what a conformant one refuses (W at an A-only one): nothing was.
    assert sim["profiles_rejected"] == 0 and gw["profiles_failed"] == {} and gw["rejected"] == {}
    assert gw["flagged"]["not_following"] >= 2 and gw["flagged"]["not_drawing"] >= 1
    log = (logs / "ocpp_gateway.log").read_text()
    assert "home-ev-00010 connector 1 (ev-00010)" in log and "not_following set" in log
