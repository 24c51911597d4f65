"""The policy interface every controller implements: baselines, the learner, the oracle.

A policy sees a `Decision` — the state vector, the feasible bounds and the observation it was
built from — and returns how many EVs charge. It never sees the simulator. Policies by name
(`--policy NAME`) are in `common.control.registry`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from common.control.dispatch import predicted_fleet_kw
from common.control.observation import FleetView
from common.control.state import FleetSets
from common.model.config import MINUTES_PER_DAY, Case, Config


@dataclass(frozen=True)
class Decision:
    """Everything known at a control step. `view` is live: read it only inside `act`."""

    case: Case
    day: int
    now_min: int
    state: np.ndarray
    features: tuple[str, ...]
    sets: FleetSets
    view: FleetView
    signal_kw: np.ndarray  # per sim step of the control step: reference ahead, or latest PV held
    step_min: int

    @property
    def n_min(self) -> int:
        return self.sets.n_min

    @property
    def n_max(self) -> int:
        return self.sets.n_max

    @property
    def minute_of_day(self) -> int:
        return self.now_min % MINUTES_PER_DAY

    @cached_property
    def predicted_fleet_kw(self) -> np.ndarray:
        """(n_max + 1, steps) fleet power of each action over this control step."""
        return predicted_fleet_kw(self.sets, self.view, self.signal_kw.size, self.step_min)


class Policy(ABC):
    """Chooses a_t ∈ H_t. `reset` is called once before a run with its configuration."""

    name: str = "policy"

    def reset(self, config: Config, case: Case) -> None:  # noqa: B027 - most policies keep no state
        """Prepare for a run (seed streams, load what is needed)."""

    @abstractmethod
    def act(self, decision: Decision) -> int:
        """The number of EVs to charge, within [decision.n_min, decision.n_max]."""
