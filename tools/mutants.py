"""Mutation check of the learned controller: does the suite notice when the learned decision is not used?

    python tools/mutants.py                   # the whole suite
    python tools/mutants.py tests/learn -x    # pytest's arguments: only these tests

1. `trace`: the tests run unchanged, and each one that reaches `QFunction.best` (common/learn/qfunction.py, the
   decision of every learned policy: simulate, evaluate, reproduce, the aggregator) is recorded — in pytest's
   own process or in any service a test starts, which inherits PYTEST_CURRENT_TEST.
2. For each mutant, `greedy` (best returns greedy's action) and `random` (an action drawn from H_t), the test
   files holding those tests run again with `best` swapped (tools/mutant_hook: a sitecustomize on PYTHONPATH,
   so the services a test starts are mutated too), and the check prints which tests fail (they kill the
   mutant) and which reached `best` and still pass (they survive it).

Exit 1 when a mutant survives every test. A run costs the tests once plus their files twice (the whole suite:
about 15 minutes on two cores).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HOOK = ROOT / "tools" / "mutant_hook"
MUTANTS = ("greedy", "random")


def run_pytest(mutant: str, args: list[str], work: Path) -> tuple[dict[str, str], set[str], float]:
    """pytest with `mutant` in force: (outcome per test, tests that reached best, seconds)."""
    report, log = work / f"{mutant}.report", work / f"{mutant}.reached"
    env = {**os.environ, "EVFLEET_MUTANT": mutant, "EVFLEET_MUTANT_REPORT": str(report),
           "EVFLEET_MUTANT_LOG": str(log),
           "PYTHONPATH": os.pathsep.join([str(HOOK), *filter(None, [os.environ.get("PYTHONPATH")])])}
    t0 = time.monotonic()
    with (work / f"{mutant}.log").open("w") as out:
        subprocess.run([sys.executable, "-m", "pytest", "-p", "mutant_report", "-p", "no:cacheprovider", "-q",
                        *args], cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, check=False)
    took = time.monotonic() - t0
    outcomes: dict[str, str] = {}
    if report.exists():
        for line in report.read_text().splitlines():
            r = json.loads(line)
            if outcomes.get(r["test"]) != "failed":  # a failure in any phase is the test's
                outcomes[r["test"]] = "failed" if r["outcome"] == "failed" else r["outcome"]
    reached = set(log.read_text().split("\n")) - {""} if log.exists() else set()
    return outcomes, reached, took


def _files(tests: set[str]) -> list[str]:
    return sorted({t.split("::", 1)[0] for t in tests})


def main(argv: list[str]) -> int:
    args = argv or ["tests"]
    with tempfile.TemporaryDirectory(prefix="evfleet-mutants-") as tmp:
        work = Path(tmp)
        base, reached, took = run_pytest("trace", args, work)
        broken = sorted(t for t, o in base.items() if o == "failed")
        print(f"trace: {len(base)} tests in {took:.0f} s, {len(reached)} reach QFunction.best "
              f"in {len(_files(reached))} files; {len(broken)} fail unmutated")
        for t in broken:
            print(f"  fails unmutated (left out): {t}")
        if not reached:
            print("no test reaches QFunction.best: nothing to mutate")
            return 1
        files = _files(reached)
        # `args`' options (-x, -k EXPR …) with only the files that reach best.
        options = [a for a in args if not (ROOT / a.split("::", 1)[0]).exists()]
        survived_all = False
        for mutant in MUTANTS:
            got, _, took = run_pytest(mutant, [*options, *files], work)
            killed = sorted(t for t, o in got.items() if o == "failed" and t not in broken)
            survivors = sorted(t for t in reached if got.get(t) == "passed")
            print(f"\n{mutant}: {len(killed)} tests fail, {len(survivors)} of the {len(reached)} that reach "
                  f"QFunction.best still pass ({len(got)} tests run in {took:.0f} s)")
            for t in killed:
                print(f"  fails:  {t}")
            for t in survivors:
                print(f"  passes: {t}")
            survived_all |= not killed
    return 1 if survived_all else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
