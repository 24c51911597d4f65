"""The policy interface every controller implements: baselines, the learner, the oracle.

A policy sees a `Decision` — the state vector, the feasible bounds and the observation it was
built from — and returns how many EVs charge. It never sees the simulator. Policies by name
(`--policy NAME`) are in `common.control.registry`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np

from common.control.dispatch import predicted_fleet_kw
from common.control.observation import FleetView
from common.control.state import FleetSets
from common.model.config import Case, Config
from common.model.rewards import reward
from common.model.rng import stream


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
    # The signal expected ahead, per sim step from now: the purchased reference for the next 24 h (tracking),
    # or the forecast clear sky × the forecast class's mean clear-sky index until midnight (PV: tomorrow's
    # class is not known yet). What MPC plans against.
    ahead_kw: np.ndarray | None = None
    steps_to_midnight: int | None = None  # simulation steps until the site's local midnight (None: a 24-h day)
    # With a driver model: how to get the energy (kWh) drivers are expected to bring in each simulation step from
    # now until midnight (`DepartureBeliefs.arrivals_ahead`), read as `arrivals_kwh` by the policies that plan for
    # the stays the site expects (MPC); computed only when one does (most decisions never read it).
    expected_arrivals: Callable[[], np.ndarray] | None = None

    @cached_property
    def arrivals_kwh(self) -> np.ndarray | None:
        """kWh expected to plug in per simulation step from now until midnight (None: no driver model)."""
        return None if self.expected_arrivals is None else self.expected_arrivals()

    @property
    def n_min(self) -> int:
        return self.sets.n_min

    @property
    def n_max(self) -> int:
        return self.sets.n_max

    @property
    def minute_of_day(self) -> int:
        """The site's wall-clock minute of the day: the state's `t`."""
        return int(self.state[0])

    @cached_property
    def predicted_fleet_kw(self) -> np.ndarray:
        """(n_max + 1, steps) fleet power of each action over this control step."""
        return predicted_fleet_kw(self.sets, self.view, self.signal_kw.size, self.step_min)

    @cached_property
    def predicted_rewards(self) -> np.ndarray:
        """r̂(s, a) for a = n_min … n_max: each action's reward over this control step, predicted from the
        observation and the signal ahead (docs/design.md §7.2). Greedy takes its argmax; the learner
        adds what it learns to it."""
        kw = self.predicted_fleet_kw[self.n_min : self.n_max + 1]
        return reward(self.case, kw, self.signal_kw[None, :]).sum(axis=1)

    @cached_property
    def predicted_energy(self) -> np.ndarray:
        """kWh each action a = n_min … n_max would deliver over this control step (from the same prediction)."""
        kw = self.predicted_fleet_kw[self.n_min : self.n_max + 1]
        return kw.sum(axis=1) * (self.step_min / 60.0)

    @cached_property
    def greedy_action(self) -> int:
        """argmax over H_t of `predicted_rewards`; ties to the smallest action."""
        return self.n_min + int(self.predicted_rewards.argmax())

    def select(self, names: tuple[str, ...]) -> np.ndarray:
        """The state's values of the features `names` (a subset of `features`, in that order)."""
        return self.state[_feature_index(self.features, tuple(names))]


@lru_cache(maxsize=64)
def _feature_index(features: tuple[str, ...], names: tuple[str, ...]) -> np.ndarray:
    missing = [n for n in names if n not in features]
    if missing:
        raise KeyError(f"features {missing} are not in this decision's state {list(features)}")
    return np.array([features.index(n) for n in names], dtype=np.int64)


class Policy(ABC):
    """Chooses a_t ∈ H_t. `reset` is called once before a run with its configuration."""

    name: str = "policy"

    def reset(self, config: Config, case: Case) -> None:  # noqa: B027 - most policies keep no state
        """Prepare for a run (seed streams, load what is needed)."""

    @abstractmethod
    def act(self, decision: Decision) -> int:
        """The number of EVs to charge, within [decision.n_min, decision.n_max]."""


class PolicyStream:
    """A policy's own random generator: the run's `policy` stream `key`, set by `reset` (no global RNG)."""

    def __init__(self, key: int) -> None:
        self.key = key
        self._rng: np.random.Generator | None = None

    def reset(self, config: Config) -> None:
        self._rng = stream(config.seed, "policy", self.key)

    @property
    def generator(self) -> np.random.Generator:
        if self._rng is None:
            raise RuntimeError("the policy's reset() must be called before it draws")
        return self._rng
