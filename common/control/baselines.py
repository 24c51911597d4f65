"""The baselines of docs/design.md §7: what a learned policy must beat to be worth its cost.

By name through `common.control.registry` (`--policy uncontrolled|latest|random|greedy`).
"""

from __future__ import annotations

import numpy as np

from common.control.policy import Decision, Policy, PolicyStream
from common.model.config import Case, Config


class Uncontrolled(Policy):
    """Charge everything that can charge, now: a = n_max."""

    name = "uncontrolled"

    def act(self, decision: Decision) -> int:
        return decision.n_max


class Latest(Policy):
    """Charge only what must charge now: a = n_min."""

    name = "latest"

    def act(self, decision: Decision) -> int:
        return decision.n_min


class RandomPolicy(Policy):
    """Uniform over H_t, from the run's own `policy` stream."""

    name = "random"

    def __init__(self, stream_key: int = 0) -> None:
        self.stream_key = stream_key
        self._stream = PolicyStream(stream_key)

    def reset(self, config: Config, case: Case) -> None:
        self._stream.reset(config)

    @property
    def generator(self) -> np.random.Generator:
        return self._stream.generator

    def act(self, decision: Decision) -> int:
        return int(self.generator.integers(decision.n_min, decision.n_max + 1))


class MyopicGreedy(Policy):
    """The a ∈ H_t with the best immediate reward over this control step; ties to the smallest a.

    It predicts the fleet's power from the observation and takes the reference ahead, or the
    latest PV sample held for the step: no foresight beyond the present.
    """

    name = "greedy"

    def act(self, decision: Decision) -> int:
        return decision.greedy_action
