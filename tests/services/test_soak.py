"""The soak benchmark at reduced size (issue 6 item 6): garbage, a kill -9 and a restart, nothing lost."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_soak_reduced(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "soak.py"), "--evs", "300", "--days", "2",
                           "--garbage", "0.05", "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    r = json.loads((tmp_path / "soak.json").read_text())
    assert r["deadline_misses"] == 0 and r["departures"] > 0
    assert r["orphan_steps"] > 0  # the aggregator really was down for a while
    assert r["experience_rows"] == r["lived_control_steps"] > 0
    assert r["rows_lost"] == r["rows_unexpected"] == r["rows_duplicated"] == 0
    assert r["garbage_sent"] > 0
    assert sum(r["aggregator_2"]["rejected"].values()) + sum(r["stations"]["rejected"].values()) > 0
    assert "decision latency" in proc.stdout and "experience rows" in proc.stdout
