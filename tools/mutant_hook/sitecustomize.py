"""The mutation check's hook (tools/mutants.py), on PYTHONPATH of every process of a run: pytest, its workers and
every service they start. With EVFLEET_MUTANT set, `QFunction.best` (common/learn/qfunction.py: the learned
controller's decision) is swapped once the module is imported:

- `trace`: unchanged, but every test that reaches it is written to EVFLEET_MUTANT_LOG;
- `greedy`: greedy's action, as if no Q-function were learned;
- `random`: an action drawn uniformly from H_t (seed 0 in each process).

Without EVFLEET_MUTANT it does nothing.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import os
import sys

MUTANT = os.environ.get("EVFLEET_MUTANT", "")
TARGET = "common.learn.qfunction"


def _record(seen: set[str]) -> None:
    test = os.environ.get("PYTEST_CURRENT_TEST", "").rsplit(" (", 1)[0]  # "path::name[param] (call)"
    log = os.environ.get("EVFLEET_MUTANT_LOG")
    if test and log and test not in seen:
        seen.add(test)
        with open(log, "a", encoding="utf-8") as f:  # one line per write: processes append side by side
            f.write(test + "\n")


def _patch(module) -> None:
    import numpy as np

    original = module.QFunction.best
    rng = np.random.default_rng(0)
    seen: set[str] = set()

    def trace(self, decision):
        _record(seen)
        return original(self, decision)

    def greedy(self, decision):
        _record(seen)
        return int(decision.greedy_action)

    def uniform(self, decision):
        _record(seen)
        return int(rng.integers(decision.n_min, decision.n_max + 1))

    module.QFunction.best = {"trace": trace, "greedy": greedy, "random": uniform}[MUTANT]


class _PatchAfterImport(importlib.abc.MetaPathFinder):
    """Finds the target as the path finder does, and patches it once its code has run."""

    def find_spec(self, name, path, target=None):
        if name != TARGET:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is None or spec.loader is None:
            return spec
        run = spec.loader.exec_module

        def exec_module(module) -> None:
            run(module)
            _patch(module)

        spec.loader.exec_module = exec_module  # type: ignore[method-assign]
        return spec


if MUTANT:
    if MUTANT not in ("trace", "greedy", "random"):
        raise SystemExit(f"EVFLEET_MUTANT: {MUTANT!r}: choose trace, greedy or random")
    sys.meta_path.insert(0, _PatchAfterImport())
