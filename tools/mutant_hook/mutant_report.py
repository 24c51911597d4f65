"""pytest plugin of the mutation check (tools/mutants.py): each test's outcome, one JSON line, to
EVFLEET_MUTANT_REPORT (on the controller: with xdist, the workers' reports arrive there)."""

from __future__ import annotations

import json
import os


def pytest_runtest_logreport(report) -> None:
    path = os.environ.get("EVFLEET_MUTANT_REPORT")
    if not path or os.environ.get("PYTEST_XDIST_WORKER"):
        return
    if report.when == "call" or report.outcome != "passed":  # a failing set-up or teardown counts too
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps({"test": report.nodeid, "when": report.when, "outcome": report.outcome}) + "\n")
