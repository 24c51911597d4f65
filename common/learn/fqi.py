"""Fitted Q-iteration over tree ensembles (docs/design.md §6, the paper's Algorithm 1).

The learner follows scikit-learn's conventions: parameters in `__init__`, `fit(experience)`,
seeded, no hidden globals. Q takes the state features and the action (a number of EVs) as one
input row. Targets maximise over the exact feasible set H' stored with each transition:
infeasible actions are never evaluated, so never used in a target.

Two ways to run the same iteration `y = r + γ max_{a'∈H'} Q^{k−1}(s', a')`:

- `exact=True` (`--exact-paper`): every day, from Q⁰ = 0, K times: regrow the ensemble on the
  new targets. What the paper does; costly.
- default: warm-start day d from day d−1's Q; grow the trees once per day on the first targets,
  then refresh only their leaf values for the remaining iterations. With the structure frozen,
  a leaf's value is the (in-bag weighted) mean of its targets, so the refresh is exactly what
  regrowing would give for that structure; the max over H' for all transitions is one sparse
  product followed by a segmented max.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from sklearn.ensemble import ExtraTreesRegressor, RandomForestRegressor

from common.control.policy import Decision, Policy
from common.learn.forest import FlatForest
from common.model.config import Case, Config
from common.model.rng import stream

REGRESSORS = ("extra_trees", "random_forest")


def epsilon(day: int, eps0: float = 0.05, c0: float = 0.025) -> float:
    """ε_d = max(ε0, 1 − c0·d): day 0 is random, exploration fades by c0 per day."""
    return max(eps0, 1.0 - c0 * day)


class Experience:
    """Transitions (s, a, r, s', H') of every control step, in growable arrays."""

    def __init__(self, n_features: int, capacity: int = 1024) -> None:
        self.n_features = n_features
        self.n = 0
        self._s = np.empty((capacity, n_features))
        self._s2 = np.empty((capacity, n_features))
        self._a = np.empty(capacity, dtype=np.int64)
        self._r = np.empty(capacity)
        self._h2 = np.empty((capacity, 2), dtype=np.int64)

    def add(self, state: np.ndarray, action: int, reward: float, next_state: np.ndarray,
            next_n_min: int, next_n_max: int) -> None:
        if self.n == self._a.size:
            self._grow()
        i = self.n
        self._s[i], self._a[i], self._r[i], self._s2[i] = state, action, reward, next_state
        self._h2[i] = (next_n_min, next_n_max)
        self.n += 1

    def _grow(self) -> None:
        for name in ("_s", "_s2", "_a", "_r", "_h2"):
            old = getattr(self, name)
            new = np.empty((old.shape[0] * 2, *old.shape[1:]), dtype=old.dtype)
            new[: old.shape[0]] = old
            setattr(self, name, new)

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


def state_action_rows(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Regressor input: the state features followed by the action."""
    return np.column_stack([states, actions.astype(np.float64)])


def candidate_rows(next_states: np.ndarray, bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every (s', a') with a' ∈ H', grouped by transition; and each group's first row."""
    sizes = bounds[:, 1] - bounds[:, 0] + 1
    if np.any(sizes < 1):
        raise ValueError("a feasible set is empty (n_max' < n_min')")
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    group = np.repeat(np.arange(sizes.size), sizes)
    actions = np.arange(group.size) - starts[group] + bounds[group, 0]
    return state_action_rows(next_states[group], actions), starts


def _predict(model: object, forest: FlatForest, x: np.ndarray) -> np.ndarray:
    """Q(x) from the grown trees' leaves and the (possibly refreshed) values in `forest`.

    scikit-learn's own parallel predict sums the trees in thread order, which changes the last
    bits from run to run; its `apply` is exact, and the mean is taken here in a fixed order.
    """
    leaves = model.apply(x) + forest.roots[None, :]  # type: ignore[attr-defined]
    return forest.value[leaves].mean(axis=1)


def _group_max(q: np.ndarray, starts: np.ndarray) -> np.ndarray:
    return np.maximum.reduceat(q, starts) if q.size else np.zeros(0)


@dataclass
class _Frozen:
    """A grown ensemble with its structure frozen: refresh = b @ y, Q(candidates) = a @ value."""

    model: ExtraTreesRegressor | RandomForestRegressor
    forest: FlatForest
    b: sparse.csr_matrix
    a: sparse.csr_matrix
    has: np.ndarray


@dataclass
class FitReport:
    """What one call of `fit` did; `convergence[k]` is C^k of docs/design.md §6."""

    iterations: int
    convergence: list[float] = field(default_factory=list)
    mean_best_q: list[float] = field(default_factory=list)
    seconds: float = 0.0
    n_transitions: int = 0
    n_candidates: int = 0


class FittedQIteration:
    """Fitted Q-iteration with a tree-ensemble regressor.

    Parameters
    ----------
    regressor: "extra_trees" (Ernst et al. 2005) or "random_forest" (the paper's).
    n_estimators, min_samples_leaf, max_features: of the ensemble.
    gamma: discount. n_iterations: K, iterations per fit.
    exact: regrow the trees at every iteration from Q⁰ = 0 (the paper's plain algorithm).
    warm_start: (fast learner) start a fit from the previous fit's Q instead of Q⁰ = 0.
    regrow: (fast learner) how many times a fit grows new trees, spread over its K iterations;
        between growths only the leaf values are refreshed.
    random_state: seeds the ensembles (day d uses random_state + d).
    n_jobs: for growing and applying the trees.
    """

    def __init__(self, regressor: str = "extra_trees", n_estimators: int = 50, gamma: float = 0.95,
                 n_iterations: int = 25, min_samples_leaf: int = 1, max_features: float | None = 1.0,
                 exact: bool = False, warm_start: bool = True, regrow: int = 1, random_state: int = 0,
                 n_jobs: int = -1) -> None:
        self.regressor = regressor
        self.n_estimators = n_estimators
        self.gamma = gamma
        self.n_iterations = n_iterations
        self.min_samples_leaf = min_samples_leaf
        self.max_features = max_features
        self.exact = exact
        self.warm_start = warm_start
        self.regrow = regrow
        self.random_state = random_state
        self.n_jobs = n_jobs
        self.forest_: FlatForest | None = None
        self.n_fits_ = 0
        self._model: ExtraTreesRegressor | RandomForestRegressor | None = None
        self._best = np.zeros(0)  # max over H' of the current Q, per transition fitted on

    def get_params(self) -> dict:
        return {k: getattr(self, k) for k in ("regressor", "n_estimators", "gamma", "n_iterations",
                                               "min_samples_leaf", "max_features", "exact", "warm_start", "regrow",
                                               "random_state")}

    def _ensemble(self, seed: int) -> ExtraTreesRegressor | RandomForestRegressor:
        kw = dict(n_estimators=self.n_estimators, min_samples_leaf=self.min_samples_leaf,
                  max_features=self.max_features, random_state=seed, n_jobs=self.n_jobs)
        if self.regressor == "extra_trees":
            return ExtraTreesRegressor(**kw)
        if self.regressor == "random_forest":
            return RandomForestRegressor(**kw)
        raise ValueError(f"unknown regressor {self.regressor!r}; choose one of {', '.join(REGRESSORS)}")

    def fit(self, experience: Experience) -> FitReport:
        """Refit Q on all experience so far (the end-of-day step of Algorithm 1)."""
        t0 = time.perf_counter()
        x = state_action_rows(experience.states, experience.actions)
        r = experience.rewards
        cand, starts = candidate_rows(experience.next_states, experience.next_bounds)
        seed = self.random_state + self.n_fits_
        report = FitReport(self.n_iterations, n_transitions=r.size, n_candidates=cand.shape[0])
        if self.exact:
            self._fit_exact(x, r, cand, starts, seed, report)
        else:
            self._fit_fast(x, r, cand, starts, seed, report)
        self.n_fits_ += 1
        report.seconds = time.perf_counter() - t0
        return report

    def _log(self, report: FitReport, best: np.ndarray) -> None:
        q = float(best.mean())
        if report.mean_best_q:
            prev = report.mean_best_q[-1]
            report.convergence.append((q - prev) ** 2 / prev**2 if prev != 0 else float("inf"))
        report.mean_best_q.append(q)

    def _fit_exact(self, x: np.ndarray, r: np.ndarray, cand: np.ndarray, starts: np.ndarray, seed: int,
                   report: FitReport) -> None:
        y = r.copy()  # Q⁰ = 0
        model = None
        for _ in range(self.n_iterations):
            model = self._ensemble(seed).fit(x, y)
            best = _group_max(_predict(model, FlatForest.from_sklearn(model), cand), starts)
            self._log(report, best)
            y = r + self.gamma * best
        self._model = model
        self.forest_ = FlatForest.from_sklearn(model)

    def _warm_targets(self, r: np.ndarray, cand: np.ndarray, starts: np.ndarray, report: FitReport) -> np.ndarray:
        """y¹ from the previous fit's Q: its best values for old transitions, a predict for new ones."""
        if self._model is None or not self.warm_start:
            return r
        known = self._best.size
        if known > r.size:
            raise ValueError("experience shrank since the last fit: fit a new learner")
        first = starts[known] if known < r.size else cand.shape[0]
        new = _group_max(_predict(self._model, self.forest_, cand[first:]), starts[known:] - first) \
            if first < cand.shape[0] else np.zeros(0)
        prev_best = np.concatenate([self._best, new])
        self._log(report, prev_best)
        return r + self.gamma * prev_best

    def _grow(self, x: np.ndarray, y: np.ndarray, cand: np.ndarray, seed: int) -> _Frozen:
        """Grow an ensemble on (x, y) and the sparse maps that refresh and evaluate its leaves."""
        model = self._ensemble(seed).fit(x, y)
        forest = FlatForest.from_sklearn(model)
        offsets = forest.roots[None, :]
        train_leaf = model.apply(x) + offsets  # (n, T) global leaf ids
        cand_leaf = model.apply(cand) + offsets  # (M, T)
        n_nodes, n_trees = forest.value.size, forest.n_trees
        weights = self._inbag_weights(model, x.shape[0])  # (n, T)
        # leaf value = Σ w·y / Σ w over the leaf's in-bag rows: refresh = B @ y
        rows = np.repeat(np.arange(x.shape[0]), n_trees)
        b = sparse.csr_matrix((weights.ravel(), (train_leaf.ravel(), rows)), shape=(n_nodes, x.shape[0]))
        leaf_weight = np.asarray(b.sum(axis=1)).ravel()
        has = leaf_weight > 0
        scale = np.zeros(n_nodes)
        scale[has] = 1.0 / leaf_weight[has]
        # Q(cand) = mean over trees of the leaf values: A @ value
        a = sparse.csr_matrix(
            (np.full(cand_leaf.size, 1.0 / n_trees), cand_leaf.ravel(), np.arange(0, cand_leaf.size + 1, n_trees)),
            shape=(cand.shape[0], n_nodes),
        )
        return _Frozen(model, forest, sparse.diags(scale) @ b, a, has)

    def _fit_fast(self, x: np.ndarray, r: np.ndarray, cand: np.ndarray, starts: np.ndarray, seed: int,
                  report: FitReport) -> None:
        y = self._warm_targets(r, cand, starts, report)
        k = self.n_iterations
        grow_at = set(np.unique(np.round(np.linspace(0, k - 1, max(1, min(self.regrow, k)))).astype(int)).tolist())
        frozen: _Frozen | None = None
        value = np.zeros(0)
        for i in range(k):
            if i in grow_at:
                frozen = self._grow(x, y, cand, seed + 7919 * i)
                value = frozen.forest.value  # the grown leaves already hold B @ y
            else:
                assert frozen is not None
                value = np.where(frozen.has, frozen.b @ y, value)  # refresh the leaves only
            best = _group_max(frozen.a @ value, starts)
            self._log(report, best)
            y = r + self.gamma * best
        assert frozen is not None
        self._best = best
        frozen.forest.value = value
        self._model = frozen.model
        self.forest_ = frozen.forest

    @staticmethod
    def _inbag_weights(model: object, n: int) -> np.ndarray:
        """How often each row is in each tree's sample: 1 for extra-trees, bootstrap counts for RF."""
        if not getattr(model, "bootstrap", False):
            return np.ones((n, len(model.estimators_)))  # type: ignore[attr-defined]
        from sklearn.ensemble._forest import _generate_sample_indices, _get_n_samples_bootstrap

        n_boot = _get_n_samples_bootstrap(n, model.max_samples, None)  # type: ignore[attr-defined]
        cols = [np.bincount(_generate_sample_indices(est.random_state, n, n_boot, None), minlength=n)
                for est in model.estimators_]  # type: ignore[attr-defined]
        return np.column_stack(cols).astype(np.float64)

    def q_values(self, state: np.ndarray, n_min: int, n_max: int) -> np.ndarray:
        """Q(s, a) for a = n_min … n_max."""
        if self.forest_ is None:
            raise RuntimeError("FittedQIteration is not fitted")
        return q_values(self.forest_, state, n_min, n_max)


def q_values(forest: FlatForest, state: np.ndarray, n_min: int, n_max: int) -> np.ndarray:
    actions = np.arange(n_min, n_max + 1)
    return forest.predict(state_action_rows(np.broadcast_to(state, (actions.size, state.size)), actions))


def greedy_action(forest: FlatForest, state: np.ndarray, n_min: int, n_max: int) -> int:
    """argmax over the whole feasible set; ties to the smallest action."""
    return n_min + int(np.argmax(q_values(forest, state, n_min, n_max)))


class FQIPolicy(Policy):
    """Acts by exact argmax of a Q-function over H_t; explores ε of the time (uniform in H_t).

    Its random generator is the run's `policy` stream `stream_key`, set by `reset`; a policy with a
    Q-function and ε = 0 never draws from it.
    """

    name = "fqi"

    def __init__(self, forest: FlatForest | None = None, epsilon: float = 0.0, stream_key: int = 1) -> None:
        self.forest = forest
        self.epsilon = epsilon
        self.stream_key = stream_key
        self._rng: np.random.Generator | None = None

    def reset(self, config: Config, case: Case) -> None:
        self._rng = stream(config.seed, "policy", self.stream_key)

    @property
    def generator(self) -> np.random.Generator:
        if self._rng is None:
            raise RuntimeError(f"{type(self).__name__}.reset() must be called before exploring")
        return self._rng

    def act(self, decision: Decision) -> int:
        if self.forest is None or (self.epsilon > 0 and self.generator.random() < self.epsilon):
            return int(self.generator.integers(decision.n_min, decision.n_max + 1))
        return greedy_action(self.forest, decision.state, decision.n_min, decision.n_max)


def load_policy(path: object, config: Config, case: Case) -> FQIPolicy:
    """A greedy FQI policy from a model file, checked against the case and its features."""
    from pathlib import Path

    from common.control.state import feature_names
    from common.learn.qmodel import QModel

    model = QModel.load(Path(str(path)), case=case, features=feature_names(case))
    return FQIPolicy(model.forest, epsilon=0.0)
