"""What the learner keeps: one `Observed` per decision, and transitions between them in growable arrays.

A transition is `(s, a, r, s', H')` (docs/design.md §6) plus what the residual learner needs
(§7.6): `r̂(s, a)` and greedy's action at `s`, and for the successor `r̂(s', a')` of every candidate
`a' ∈ H'` and greedy's action at `s'`. The plain algorithm (`--exact-paper`) ignores the extras.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.control.policy import Decision


@dataclass(frozen=True)
class Observed:
    """What the learner keeps of one decision: its features, H and the predicted rewards over H."""

    state: np.ndarray  # the learner's features, in its order
    n_min: int
    n_max: int
    rhat: np.ndarray  # r̂(s, a) for a = n_min … n_max
    energy: np.ndarray | None = None  # kWh each a would deliver over the step (None: zeros)

    def __post_init__(self) -> None:
        if self.energy is None:
            object.__setattr__(self, "energy", np.zeros_like(self.rhat))

    @classmethod
    def of(cls, decision: Decision, features: tuple[str, ...]) -> Observed:
        return cls(decision.select(features), decision.n_min, decision.n_max,
                   np.asarray(decision.predicted_rewards, dtype=np.float64),
                   np.asarray(decision.predicted_energy, dtype=np.float64))

    @property
    def greedy(self) -> int:
        """Greedy's action: argmax of r̂ over H, ties to the smallest."""
        return self.n_min + int(np.argmax(self.rhat))

    def rhat_of(self, action: int) -> float:
        return float(self.rhat[action - self.n_min])

    def energy_of(self, action: int) -> float:
        return float(self.energy[action - self.n_min])  # type: ignore[index]


class Experience:
    """Transitions of every control step so far; arrays grow by doubling."""

    def __init__(self, n_features: int, capacity: int = 1024, features: tuple[str, ...] = ()) -> None:
        """`features` names the state columns (the learner reads the post-decision ones by name)."""
        if features and len(features) != n_features:
            raise ValueError(f"{len(features)} feature names for {n_features} columns")
        self.n_features = n_features
        self.features = tuple(features)
        self.n = 0
        self._s = np.empty((capacity, n_features))
        self._s2 = np.empty((capacity, n_features))
        self._a = np.empty(capacity, dtype=np.int64)
        self._r = np.empty(capacity)
        self._h2 = np.empty((capacity, 2), dtype=np.int64)
        self._rhat = np.empty(capacity)  # r̂(s, a)
        self._g = np.empty(capacity, dtype=np.int64)  # greedy's action at s
        self._g2 = np.empty(capacity, dtype=np.int64)  # greedy's action at s'
        self._e = np.empty(capacity)  # kWh a delivers over the step
        self._c = np.empty(capacity * 8)  # r̂(s', a') of every candidate, grouped by transition
        self._ce = np.empty(capacity * 8)  # kWh of every candidate
        self._nc = 0

    def add(self, state: np.ndarray, action: int, reward: float, next_state: np.ndarray,
            next_n_min: int, next_n_max: int, rhat: float = 0.0, greedy: int = 0,
            next_rhat: np.ndarray | None = None, next_greedy: int | None = None, energy: float = 0.0,
            next_energy: np.ndarray | None = None) -> None:
        """One transition. Without the residual extras (`rhat`, `next_rhat`, the energies …) they are zero: the
        plain algorithm's experience."""
        if self.n == self._a.size:
            self._grow()
        size = next_n_max - next_n_min + 1
        if size < 1:
            raise ValueError("a feasible set is empty (n_max' < n_min')")
        cand = np.zeros(size) if next_rhat is None else np.asarray(next_rhat, dtype=np.float64)
        if cand.shape != (size,):
            raise ValueError(f"next_rhat has {cand.size} values for |H'| = {size}")
        cand_e = np.zeros(size) if next_energy is None else np.asarray(next_energy, dtype=np.float64)
        if cand_e.shape != (size,):
            raise ValueError(f"next_energy has {cand_e.size} values for |H'| = {size}")
        while self._nc + size > self._c.size:
            self._c = np.concatenate([self._c, np.empty(self._c.size)])
            self._ce = np.concatenate([self._ce, np.empty(self._ce.size)])
        i = self.n
        self._s[i], self._a[i], self._r[i], self._s2[i] = state, action, reward, next_state
        self._h2[i] = (next_n_min, next_n_max)
        self._rhat[i], self._g[i] = rhat, greedy
        self._g2[i] = next_n_min if next_greedy is None else next_greedy
        self._e[i] = energy
        self._c[self._nc : self._nc + size] = cand
        self._ce[self._nc : self._nc + size] = cand_e
        self._nc += size
        self.n += 1

    def add_observed(self, s: Observed, action: int, reward: float, s2: Observed) -> None:
        self.add(s.state, action, reward, s2.state, s2.n_min, s2.n_max, s.rhat_of(action), s.greedy, s2.rhat,
                 s2.greedy, s.energy_of(action), s2.energy)

    def _grow(self) -> None:
        for name in ("_s", "_s2", "_a", "_r", "_h2", "_rhat", "_g", "_g2", "_e"):
            old = getattr(self, name)
            new = np.empty((old.shape[0] * 2, *old.shape[1:]), dtype=old.dtype)
            new[: old.shape[0]] = old
            setattr(self, name, new)

    def copy(self) -> Experience:
        """A copy of the transitions so far (a refit thread's own, while the loop appends)."""
        out = Experience(self.n_features, capacity=max(1, self.n), features=self.features)
        for name in ("_s", "_s2", "_a", "_r", "_h2", "_rhat", "_g", "_g2", "_e"):
            getattr(out, name)[: self.n] = getattr(self, name)[: self.n]
        out._c = self._c[: max(1, self._nc)].copy()
        out._ce = self._ce[: max(1, self._nc)].copy()
        out._nc, out.n = self._nc, self.n
        return out

    def with_rewards(self, rewards: np.ndarray) -> Experience:
        """A copy whose rewards are `rewards` (one per transition): a drill's deliberately bad learning."""
        r = np.asarray(rewards, dtype=np.float64)
        if r.shape != (self.n,):
            raise ValueError(f"{r.size} rewards for {self.n} transitions")
        out = self.copy()
        out._r[: self.n] = r
        return out

    @property
    def states(self) -> np.ndarray:
        return self._s[: self.n]

    @property
    def actions(self) -> np.ndarray:
        return self._a[: self.n]

    @property
    def rewards(self) -> np.ndarray:
        return self._r[: self.n]

    @property
    def next_states(self) -> np.ndarray:
        return self._s2[: self.n]

    @property
    def next_bounds(self) -> np.ndarray:
        return self._h2[: self.n]

    @property
    def predicted(self) -> np.ndarray:
        """r̂(s, a) of every transition."""
        return self._rhat[: self.n]

    @property
    def greedy(self) -> np.ndarray:
        return self._g[: self.n]

    @property
    def next_greedy(self) -> np.ndarray:
        return self._g2[: self.n]

    @property
    def next_predicted(self) -> np.ndarray:
        """r̂(s', a') of every candidate a' ∈ H' of every transition, grouped like `candidate_rows`."""
        return self._c[: self._nc]

    @property
    def energies(self) -> np.ndarray:
        """kWh the recorded action delivered over its step (as predicted), per transition."""
        return self._e[: self.n]

    @property
    def next_energies(self) -> np.ndarray:
        """kWh of every candidate a' ∈ H', grouped like `next_predicted`."""
        return self._ce[: self._nc]
