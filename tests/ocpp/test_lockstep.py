"""`evfleet up --stations ocpp`: the simulated fleet as OCPP 2.0.1 stations behind `evfleet ocpp-gateway`, in
lockstep, writes the very files of `evfleet simulate` (byte for byte), and every profile the gateway sent was
one a conformant station accepts."""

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


def test_up_over_ocpp_equals_simulate(tmp_path):
    days, seed, evs, case = 1, 5, 20, Case.load
    out = tmp_path / "up"
    proc = subprocess.run(
        [sys.executable, "-m", "services", "up", "--stations", "ocpp", "--case", case.value, "--policy", "greedy",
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
    assert sorted(p.name for p in out.iterdir()) == ["logs", "power_last_day.png", "summary.json", "trace.csv"]
    stats = json.loads((out / "logs" / "ocpp_gateway_stats.json").read_text())
    # Every command became a profile the simulated (conformant) stations accepted, or an unchanged one not sent.
    assert stats["profiles_failed"] == {} and stats["rejected"] == {}
    assert stats["profiles_sent"] + stats["profiles_unchanged"] == stats["commands"] > 0
    assert stats["evs"] == evs and stats["batches"] == days * 144 + 1
    sim_log = (out / "logs" / "charger_sim.log").read_text()
    assert "0 without an aggregator" in sim_log and "rejected {}" in sim_log
