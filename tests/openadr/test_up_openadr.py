"""`evfleet up --reference openadr`: a lab VTN sends the load case's curve, the VEN publishes it, and the day's
files equal those of the same curve from a file (`up --reference FILE`), byte for byte."""

from __future__ import annotations

import json

import pytest

from common.model.config import Case, Config
from common.sim.simulator import REFERENCE_DAYS_AHEAD, simulated_reference
from services.runner import UpOptions, run_services

pytestmark = pytest.mark.slow


def test_a_day_on_the_vtns_curve_equals_the_day_on_the_same_curve_from_a_file(tmp_path):
    cfg = Config(seed=3).with_fleet_size(12)
    start, step, values = simulated_reference(cfg, Case.load, 0, 1 + REFERENCE_DAYS_AHEAD)
    curve = tmp_path / "curve.json"
    curve.write_text(json.dumps({"start": start, "step_s": step, "values_kw": values.tolist()}))
    runs = {}
    for name, reference in (("file", str(curve)), ("openadr", "openadr")):
        opts = UpOptions(case=Case.load, policy="greedy", model=None, days=1, speed=0.0, out=tmp_path / name,
                         seed=3, evs=12, timeout_s=120, reference=reference)
        run_services(opts)
        runs[name] = {f: (opts.out / f).read_bytes() for f in ("summary.json", "trace.csv")}
    assert runs["openadr"] == runs["file"]
    logs = tmp_path / "openadr" / "logs"
    assert list(json.loads((logs / "openadr_vtn_reports.json").read_text())["opts"].values()) == ["optIn"]
    assert json.loads((logs / "openadr_ven_stats.json").read_text())["opt_in"] == 1
