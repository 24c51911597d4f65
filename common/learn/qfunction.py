"""A fitted Q-function and how to read it: the regressor's input rows and Q over a decision's H_t."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.control.policy import Decision
from common.learn.forest import FlatForest


def state_action_rows(states: np.ndarray, actions: np.ndarray, greedy: np.ndarray | None = None) -> np.ndarray:
    """Regressor input: the state features, the action and (with `greedy`) the action minus greedy's."""
    a = np.asarray(actions, dtype=np.float64)
    cols = [states, a] if greedy is None else [states, a, a - np.asarray(greedy, dtype=np.float64)]
    return np.column_stack(cols)


def window_bounds(n_min: np.ndarray | int, n_max: np.ndarray | int, greedy: np.ndarray | int,
                  window: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The actions Q ranges over: H = [n_min, n_max], cut to greedy's action ± `window` (None: all of H)."""
    lo, hi = np.asarray(n_min, dtype=np.int64), np.asarray(n_max, dtype=np.int64)
    if window is None:
        return lo, hi
    g = np.asarray(greedy, dtype=np.int64)
    return np.maximum(lo, g - window), np.minimum(hi, g + window)


@dataclass(frozen=True)
class QFunction:
    """A fitted Q-function and how to read it: which state features, residual or not, `a − a_greedy` or
    not, and over which actions (all of H_t, or greedy's action ± `window` EVs)."""

    forest: FlatForest
    features: tuple[str, ...]
    residual: bool = False
    relative_action: bool = False
    window: int | None = None

    def values(self, state: np.ndarray, lo: int, hi: int, rhat: np.ndarray | None = None,
               greedy: int | None = None) -> np.ndarray:
        """Q(s, a) for a = lo … hi; `rhat` (r̂ of those actions) and `greedy` as the learner was fitted with."""
        actions = np.arange(lo, hi + 1)
        g = None if not self.relative_action else np.full(actions.size, lo if greedy is None else greedy)
        q = self.forest.predict(state_action_rows(np.broadcast_to(state, (actions.size, state.size)), actions, g))
        if self.residual:
            if rhat is None:
                raise ValueError("a residual Q-function needs r̂ of the actions")
            q = q + rhat
        return q

    def of(self, decision: Decision) -> tuple[int, np.ndarray]:
        """(lo, Q(s_t, a) for a = lo … hi): the actions this Q ranges over at a decision."""
        g = decision.greedy_action
        lo, hi = (int(x) for x in window_bounds(decision.n_min, decision.n_max, g, self.window))
        rhat = decision.predicted_rewards[lo - decision.n_min : hi - decision.n_min + 1] if self.residual else None
        return lo, self.values(decision.select(self.features), lo, hi, rhat, g if self.relative_action else None)

    def best(self, decision: Decision) -> int:
        """The exact argmax over the actions Q ranges over; ties to the smallest action."""
        lo, q = self.of(decision)
        return lo + int(np.argmax(q))
