"""The policy interface every controller implements: baselines, the learner, the oracle.

A policy sees a `Decision` — the state vector, the feasible bounds and the observation it was
built from — and returns how many EVs charge. It never sees the simulator.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from common.config import MINUTES_PER_DAY, Case, Config
from common.dispatch import predicted_fleet_kw
from common.observation import FleetView
from common.state import FleetSets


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


_REGISTRY: dict[str, Callable[..., Policy]] = {}


def register(name: str) -> Callable[[Callable[..., Policy]], Callable[..., Policy]]:
    def wrap(factory: Callable[..., Policy]) -> Callable[..., Policy]:
        _REGISTRY[name] = factory
        return factory

    return wrap


def policy_names() -> list[str]:
    import common.baselines  # noqa: F401 - registers the baselines

    return sorted([*_REGISTRY, "fqi"])


def make_policy(name: str, **options: object) -> Policy:
    """A policy by name (`evfleet simulate --policy NAME`)."""
    names = policy_names()
    if name == "fqi":
        raise ValueError("policy fqi is loaded from a model file: use resolve_policy(..., model=PATH)")
    if name not in _REGISTRY:
        raise ValueError(f"unknown policy {name!r}; choose one of {', '.join(names)}")
    return _REGISTRY[name](**options)


def resolve_policy(name: str | None, config: Config, case: Case, model: object | None = None) -> Policy:
    """The policy a command asked for: a baseline by name, or `fqi` from a model file.

    Raises ValueError (a baseline that does not exist, fqi without a model) or
    `common.qmodel.ModelError` (a model that cannot be used for this case).
    """
    if model is not None and name not in (None, "fqi"):
        raise ValueError(f"a model file is given, so the policy is fqi, not {name!r}")
    if model is not None or name == "fqi":
        if model is None:
            raise ValueError("policy fqi needs a model file (--model PATH)")
        from common.fqi import load_policy

        return load_policy(model, config, case)
    return make_policy(name or "greedy")
