"""A fitted Q-function and how to read it: the regressor's input rows and Q over a decision's H_t."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.control.policy import Decision
from common.learn.forest import FlatForest
from common.model.config import Case

# Acting trusts a learned deviation from greedy only beyond this margin (reward units), per case, where the
# learner's `deviation_margin` is None. In the PV case r̂ is flat above greedy's action (every count that covers
# the PV gets all of it), so without a margin the regression's noise alone picks among those counts, and
# charging more than needed wastes the room the afternoon's PV needs. Tuned on training seeds 100–102.
DEFAULT_MARGIN: dict[Case, float] = {Case.load: 0.0, Case.ramp: 0.0, Case.pv: 8.0}


def margin_for(margin: float | None, case: Case) -> float:
    """The deviation margin in force: the given one, or the case's default."""
    return DEFAULT_MARGIN[Case(case)] if margin is None else float(margin)


# State features that an action changes in a known way: the energy it delivers this step comes off them.
POST_DECISION = ("need_kwh", "room_kwh", "due_1h_kwh", "due_2h_kwh", "due_4h_kwh", "due_block_kwh")


def state_action_rows(states: np.ndarray, actions: np.ndarray, greedy: np.ndarray | None = None,
                      energy: np.ndarray | None = None, post: np.ndarray | None = None) -> np.ndarray:
    """Regressor input: the state features, the action, (with `greedy`) the action minus greedy's, and (with
    `energy`, kWh the action delivers this step) that energy and the post-decision value of the state columns
    `post` (indices): what would be left of them after the step, `max(0, x − energy)`. Least-laxity dispatch
    charges the most urgent EVs first, so the step's energy comes off the due energy first."""
    a = np.asarray(actions, dtype=np.float64)
    cols = [states, a]
    if greedy is not None:
        cols.append(a - np.asarray(greedy, dtype=np.float64))
    if energy is not None:
        e = np.asarray(energy, dtype=np.float64)
        cols.append(e)
        if post is not None and len(post):
            cols.append(np.maximum(0.0, states[:, post] - e[:, None]))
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
    margin: float = 0.0  # leave greedy's action only for an action this much better (in Q's own units)
    post_decision: bool = False  # the rows carry the step's energy and the post-decision features

    @property
    def post_columns(self) -> np.ndarray:
        return post_columns(self.features) if self.post_decision else np.zeros(0, dtype=np.int64)

    def values(self, state: np.ndarray, lo: int, hi: int, rhat: np.ndarray | None = None,
               greedy: int | None = None, energy: np.ndarray | None = None) -> np.ndarray:
        """Q(s, a) for a = lo … hi; `rhat` (r̂ of those actions), `greedy` and `energy` (kWh of those actions)
        as the learner was fitted with."""
        actions = np.arange(lo, hi + 1)
        g = None if not self.relative_action else np.full(actions.size, lo if greedy is None else greedy)
        if self.post_decision and energy is None:
            raise ValueError("a post-decision Q-function needs the energy of the actions")
        states = np.broadcast_to(state, (actions.size, state.size))
        rows = state_action_rows(states, actions, g, energy if self.post_decision else None, self.post_columns)
        q = self.forest.predict(rows)
        if self.residual:
            if rhat is None:
                raise ValueError("a residual Q-function needs r̂ of the actions")
            q = q + rhat
        return q

    def of(self, decision: Decision) -> tuple[int, np.ndarray]:
        """(lo, Q(s_t, a) for a = lo … hi): the actions this Q ranges over at a decision."""
        # The paper's plain Q reads neither greedy nor r̂: do not compute them for it.
        needs_greedy = self.window is not None or self.relative_action
        g = decision.greedy_action if needs_greedy else decision.n_min
        lo, hi = (int(x) for x in window_bounds(decision.n_min, decision.n_max, g, self.window))
        part = slice(lo - decision.n_min, hi - decision.n_min + 1)
        rhat = decision.predicted_rewards[part] if self.residual else None
        energy = decision.predicted_energy[part] if self.post_decision else None
        return lo, self.values(decision.select(self.features), lo, hi, rhat, g if self.relative_action else None,
                               energy)

    def best(self, decision: Decision) -> int:
        """The exact argmax over the actions Q ranges over, ties to the smallest action; with a `margin`, greedy's
        action unless the argmax beats it by more than the margin (a learned correction must be clearly
        better than the computed one to be followed: small differences are mostly the regression's noise)."""
        lo, q = self.of(decision)
        a = lo + int(np.argmax(q))
        if self.margin > 0:
            g = decision.greedy_action
            if lo <= g < lo + q.size and q[a - lo] - q[g - lo] <= self.margin:
                return g
        return a


def post_columns(features: tuple[str, ...]) -> np.ndarray:
    """Indices in `features` of the post-decision features (those of `POST_DECISION` it has)."""
    return np.array([i for i, f in enumerate(features) if f in POST_DECISION], dtype=np.int64)
