"""Fitted Q-iteration over tree ensembles (docs/design.md §6 and §7.6; the paper's Algorithm 1).

The learner follows scikit-learn's conventions: parameters in `__init__` (`get_params`,
`set_params`), `fit(experience)` returns the learner, fitted attributes (`forest_`, `n_fits_`,
`fit_report_`) exist only after a fit; seeded, no hidden globals. Unlike a scikit-learn estimator a
fit continues from the last one (the warm start of Algorithm 1's daily refit), so a fresh learner is
a fresh start. Q takes the state features and the action (a number of EVs) as one input row.
Targets maximise over the feasible set H' stored with each transition, cut to greedy's action
± `action_window` EVs (all of H' with `action_window=None`, the paper's): infeasible actions are
never evaluated, so never used in a target.

**What is learned.** The paper's learner (`residual=False`) fits Q itself:
`y = r + γ max_{a'∈H'} Q(s', a')`. evfleet's learner (`residual=True`, the default) learns only
what cannot be computed: `Q(s, a) = r̂(s, a) + C(s, a)`, with `r̂` the reward of `a` over the
control step predicted from the observation and the signal ahead (`Decision.predicted_rewards`,
what greedy maximises), and fits C on `y = (r − r̂(s, a)) + γ max_{a'∈H'} [r̂(s', a') + C(s', a')]`.
With C ≡ 0 the policy is greedy: learning can only add foresight. With `relative_action` the
regressor also sees `a − a_greedy(s)`, so "one EV more than greedy" is one split, at any hour.

**Two ways to run the same iteration.**

- `exact=True` (`--exact-paper`): every day, from Q⁰ = 0 (C⁰ = 0), K times: regrow the ensemble
  on the new targets. What the paper does; costly.
- default: warm-start day d from day d−1's Q; grow the trees once per day on the first targets,
  then refresh only their leaf values for the remaining iterations. With the structure frozen,
  a leaf's value is the (in-bag weighted) mean of its targets, so the refresh is exactly what
  regrowing would give for that structure; the max over H' for all transitions is one sparse
  product followed by a segmented max.

**Acting and exploring** (`FQIPolicy`): the argmax of Q over H_t ∩ [greedy's action ± `action_window`]
(the same window as the targets'; all of H_t for the paper's), kept at greedy's action unless the best
beats it by more than `deviation_margin`; ε of the time it explores,
either uniformly over H_t (the paper's) or around the incumbent, the action the current Q would
take plus a small random offset (evfleet's: most data lands near good actions).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from sklearn.ensemble import ExtraTreesRegressor, RandomForestRegressor

from common.control.beliefs import DRIVER_FEATURES
from common.control.policy import Decision, Policy, PolicyStream
from common.control.state import all_feature_names, default_feature_names, feature_names
from common.learn.experience import Experience
from common.learn.forest import FlatForest
from common.learn.qfunction import QFunction, margin_for, post_columns, state_action_rows, window_bounds
from common.model.config import Case, Config

REGRESSORS = ("extra_trees", "random_forest")
EXPLORATIONS = ("incumbent", "uniform")

# scikit-learn 1.9's threaded ensemble fits race on the global warning filters (a worker's `catch_warnings` +
# `resetwarnings` while another dispatch reads them: scikit-learn#32631), and under load each lost race prints
# "`sklearn.utils.parallel.delayed` should be used with …": 69,336 lines in one run of the sessions results. It
# says nothing about the fit. The filters themselves are what the race empties, so the message is dropped where
# warnings are shown instead; every other warning is shown as before.
SPURIOUS_PARALLEL_WARNING = "`sklearn.utils.parallel.delayed` should be used with `sklearn.utils.parallel.Parallel`"


def drop_spurious_parallel_warning() -> None:
    """Show every warning but scikit-learn's spurious parallel one (installed once, at import)."""
    shown = warnings.showwarning
    if getattr(shown, "drops_spurious_parallel_warning", False):
        return

    def show(message, category, filename, lineno, file=None, line=None):  # the stdlib hook's signature
        if issubclass(category, UserWarning) and SPURIOUS_PARALLEL_WARNING in str(message):
            return
        shown(message, category, filename, lineno, file, line)

    show.drops_spurious_parallel_warning = True  # type: ignore[attr-defined]
    warnings.showwarning = show


drop_spurious_parallel_warning()


def epsilon(day: int, eps0: float = 0.05, c0: float = 0.025, start: float = 1.0) -> float:
    """ε_d = max(ε0, start − c0·d): day 0 explores with `start`, exploration fades by c0 per day."""
    return max(eps0, start - c0 * day)


def candidate_rows(next_states: np.ndarray, bounds: np.ndarray, next_greedy: np.ndarray | None = None,
                   energy: np.ndarray | None = None, post: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Every (s', a') with a' in `bounds` (H', or its window), grouped by transition; each group's first row.
    `energy` (kWh of every candidate, in that order) and `post` as in `state_action_rows`."""
    sizes = bounds[:, 1] - bounds[:, 0] + 1
    if np.any(sizes < 1):
        raise ValueError("a feasible set is empty (n_max' < n_min')")
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    group = np.repeat(np.arange(sizes.size), sizes)
    actions = np.arange(group.size) - starts[group] + bounds[group, 0]
    g = None if next_greedy is None else np.asarray(next_greedy)[group]
    return state_action_rows(next_states[group], actions, g, energy, post), starts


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
    """A grown ensemble with its structure frozen, and where every row and candidate falls in it.

    `maps()` gives the sparse refresh `value = B @ y` (a leaf's value is the in-bag weighted mean of its
    rows' targets) and the evaluation `Q(candidates) = A @ value` (the mean over trees of the leaves).
    """

    model: ExtraTreesRegressor | RandomForestRegressor
    forest: FlatForest
    train_leaf: np.ndarray  # (n, T) global leaf of every row in every tree
    cand_leaf: np.ndarray  # (M, T)
    weights: np.ndarray  # (n, T) in-bag count of every row in every tree

    def maps(self) -> tuple[sparse.csr_matrix, sparse.csr_matrix, np.ndarray]:
        n, n_trees = self.train_leaf.shape
        n_nodes = self.forest.value.size
        rows = np.repeat(np.arange(n), n_trees)
        b = sparse.csr_matrix((self.weights.ravel(), (self.train_leaf.ravel(), rows)), shape=(n_nodes, n))
        leaf_weight = np.asarray(b.sum(axis=1)).ravel()
        has = leaf_weight > 0
        scale = np.zeros(n_nodes)
        scale[has] = 1.0 / leaf_weight[has]
        m = self.cand_leaf.shape[0]
        a = sparse.csr_matrix((np.full(self.cand_leaf.size, 1.0 / n_trees), self.cand_leaf.ravel(),
                               np.arange(0, self.cand_leaf.size + 1, n_trees)), shape=(m, n_nodes))
        return sparse.diags(scale) @ b, a, has

    def extend(self, x_new: np.ndarray, cand_new: np.ndarray) -> None:
        """Place new rows (in-bag in every tree) and new candidates in the frozen structure."""
        offsets = self.forest.roots[None, :]
        if x_new.shape[0]:
            self.train_leaf = np.vstack([self.train_leaf, self.model.apply(x_new) + offsets])
            self.weights = np.vstack([self.weights, np.ones((x_new.shape[0], self.forest.n_trees))])
        if cand_new.shape[0]:
            self.cand_leaf = np.vstack([self.cand_leaf, self.model.apply(cand_new) + offsets])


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
    regrow_days: (fast learner) grow new trees every this many days; on the days between, the day's
        new rows and candidates are placed in the trees as they stand (in-bag in every tree) and
        only the leaf values are refreshed, on all the experience: exact for that structure.
    residual: learn C of Q = r̂ + C (evfleet's learner) instead of Q itself (the paper's).
    relative_action: give the regressor `a − a_greedy(s)` besides `a`.
    action_window: Q ranges over greedy's action ± this many EVs (None: all of H). Actions further
        from greedy miss the reference by more than `window` EVs' power in this step alone; cutting
        them makes every target and every decision cheaper (the max and the argmax are exact over
        the window: both use the same one).
    post_decision: give the regressor the energy the action delivers this step and what it leaves of the
        fleet's need, room and due energies (the post-decision state: what an action changes is in it).
    deviation_margin: acting, keep greedy's action unless the best action's Q beats it by more than this
        (reward units: kW² in the tracking cases, kW·steps in PV). 0: the plain argmax; None: the case's
        default (`common.learn.qfunction.DEFAULT_MARGIN`).
    features: the state features Q reads: "evfleet" (the paper's state and the foresight features),
        "paper" (the paper's state) or a tuple of names.
    driver_features: also read the driver model's inputs (`DRIVER_FEATURES`: the energy likely to leave within
        the next hours): a learner trained on a site with a driver model (docs/design.md §9.7).
    explore, explore_width: how the acting policy explores while training: "incumbent" (the current
        Q's action ± up to `explore_width` EVs) or "uniform" over H_t (the paper's).
    epsilon_start, epsilon_floor, epsilon_decay: ε_d = max(floor, start − decay·d).
    random_state: seeds the ensembles (day d uses random_state + d).
    n_jobs: for growing and applying the trees.
    """

    def __init__(self, regressor: str = "extra_trees", n_estimators: int = 50, gamma: float = 0.95,
                 n_iterations: int = 25, min_samples_leaf: int = 5, max_features: float | None = 0.5,
                 exact: bool = False, warm_start: bool = True, regrow: int = 1, regrow_days: int = 2,
                 residual: bool = True,
                 relative_action: bool = True, action_window: int | None = 8,
                 deviation_margin: float | None = None, post_decision: bool = True,
                 features: str | tuple[str, ...] = "evfleet",
                 explore: str = "incumbent", explore_width: int = 2, epsilon_start: float = 1.0,
                 epsilon_floor: float = 0.05, epsilon_decay: float = 0.025, random_state: int = 0,
                 n_jobs: int = -1, driver_features: bool = False) -> None:
        self.regressor = regressor
        self.n_estimators = n_estimators
        self.gamma = gamma
        self.n_iterations = n_iterations
        self.min_samples_leaf = min_samples_leaf
        self.max_features = max_features
        self.exact = exact
        self.warm_start = warm_start
        self.regrow = regrow
        self.regrow_days = regrow_days
        self.residual = residual
        self.relative_action = relative_action
        self.action_window = action_window
        self.deviation_margin = deviation_margin
        self.post_decision = post_decision
        self.features = features
        self.explore = explore
        self.explore_width = explore_width
        self.epsilon_start = epsilon_start
        self.epsilon_floor = epsilon_floor
        self.epsilon_decay = epsilon_decay
        self.random_state = random_state
        self.n_jobs = n_jobs
        self.driver_features = driver_features
        # Fitted attributes (`forest_`, `n_fits_`, `fit_report_`) appear at the first `fit`, as scikit-learn's do.
        self._model: ExtraTreesRegressor | RandomForestRegressor | None = None
        self._frozen: _Frozen | None = None
        self._best = np.zeros(0)  # max over H' of the current Q, per transition fitted on

    @classmethod
    def paper(cls, regressor: str = "random_forest", **params: object) -> FittedQIteration:
        """The paper's algorithm as published (`--exact-paper`): Q itself, regrown K times a day from Q⁰ = 0,
        on the paper's state, exploring uniformly over H_t; its random forest by default."""
        settings = dict(exact=True, residual=False, relative_action=False, action_window=None, deviation_margin=0.0,
                        post_decision=False, features="paper", explore="uniform", min_samples_leaf=1, max_features=1.0,
                        regrow_days=1)
        return cls(regressor=regressor, **{**settings, **params})  # type: ignore[arg-type]

    _PARAMS = ("regressor", "n_estimators", "gamma", "n_iterations", "min_samples_leaf", "max_features", "exact",
               "warm_start", "regrow", "regrow_days", "residual", "relative_action", "action_window",
               "deviation_margin", "post_decision", "features", "explore", "explore_width", "epsilon_start",
               "epsilon_floor", "epsilon_decay", "random_state")

    def get_params(self, deep: bool = True) -> dict:
        """Every `__init__` parameter (scikit-learn's `get_params`; nothing here is itself an estimator)."""
        return {k: getattr(self, k) for k in (*self._PARAMS, "n_jobs", "driver_features")}

    def set_params(self, **params: object) -> FittedQIteration:
        """Set `__init__` parameters by name (scikit-learn's `set_params`); an unknown name is a ValueError."""
        known = self.get_params()
        unknown = sorted(set(params) - set(known))
        if unknown:
            raise ValueError(f"FittedQIteration has no parameter {', '.join(map(repr, unknown))}; "
                             f"it has {', '.join(known)}")
        for k, v in params.items():
            setattr(self, k, v)
        return self

    def model_params(self) -> dict:
        """The parameters a saved model records (docs/design.md §6): `n_jobs` is how it ran, not what it is, and
        `driver_features` is written only when set, so models trained without it keep their metadata."""
        params = {k: getattr(self, k) for k in self._PARAMS}
        if self.driver_features:  # recorded only when set: models trained without it keep their metadata
            params["driver_features"] = True
        if isinstance(params["features"], tuple):
            params["features"] = list(params["features"])
        return params

    @property
    def mode(self) -> str:
        """"residual" (evfleet's Q = r̂ + C) or "plain" (the paper's Q)."""
        return "residual" if self.residual else "plain"

    def feature_names(self, case: Case) -> tuple[str, ...]:
        """The state features this learner reads in `case`."""
        extra = DRIVER_FEATURES if self.driver_features else ()
        if self.features == "evfleet":
            return default_feature_names(case) + extra
        if self.features == "paper":
            return feature_names(case) + extra
        if isinstance(self.features, str):
            raise ValueError(f"unknown feature set {self.features!r}; 'evfleet', 'paper' or a tuple of names")
        names = tuple(self.features)
        unknown = [n for n in names if n not in all_feature_names(case) + DRIVER_FEATURES]
        if unknown:
            raise ValueError(f"unknown features {unknown} for the {Case(case).value} case")
        return names

    def epsilon(self, day: int) -> float:
        return epsilon(day, self.epsilon_floor, self.epsilon_decay, self.epsilon_start)

    def _ensemble(self, seed: int) -> ExtraTreesRegressor | RandomForestRegressor:
        kw = dict(n_estimators=self.n_estimators, min_samples_leaf=self.min_samples_leaf,
                  max_features=self.max_features, random_state=seed, n_jobs=self.n_jobs)
        if self.regressor == "extra_trees":
            return ExtraTreesRegressor(**kw)
        if self.regressor == "random_forest":
            return RandomForestRegressor(**kw)
        raise ValueError(f"unknown regressor {self.regressor!r}; choose one of {', '.join(REGRESSORS)}")

    def _inputs(self, experience: Experience) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x, base, candidate rows, group starts, candidate base): base = r − r̂(s, a) and the candidates'
        base r̂(s', a') for the residual learner; r and 0 for the plain one. Candidates are H' cut to
        the action window."""
        rel = self.relative_action
        post = post_columns(experience.features) if self.post_decision else None
        full = experience.next_bounds
        g2 = experience.next_greedy
        lo, hi = window_bounds(full[:, 0], full[:, 1], g2, self.action_window)
        # The kept candidates: each group's slice [lo − n_min', hi − n_min'] of its full H' block.
        full_sizes = full[:, 1] - full[:, 0] + 1
        full_starts = np.concatenate([[0], np.cumsum(full_sizes)[:-1]])
        sizes = hi - lo + 1
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        group = np.repeat(np.arange(sizes.size), sizes)
        idx = full_starts[group] + (lo - full[:, 0])[group] + (np.arange(group.size) - starts[group])
        x = state_action_rows(experience.states, experience.actions, experience.greedy if rel else None,
                              experience.energies if post is not None else None, post)
        cand, starts = candidate_rows(experience.next_states, np.column_stack([lo, hi]), g2 if rel else None,
                                      experience.next_energies[idx] if post is not None else None, post)
        if not self.residual:
            return x, experience.rewards.copy(), cand, starts, np.zeros(cand.shape[0])
        return x, experience.rewards - experience.predicted, cand, starts, experience.next_predicted[idx]

    def fit(self, experience: Experience) -> FittedQIteration:
        """Refit Q on all experience so far (the end-of-day step of Algorithm 1); the fit's figures are
        `fit_report_`. Each fit after the first continues from the last (warm start, `regrow_days`): a fresh
        learner starts from Q⁰ = 0."""
        t0 = time.perf_counter()
        x, base, cand, starts, cand_base = self._inputs(experience)
        self.n_fits_ = getattr(self, "n_fits_", 0)
        seed = self.random_state + self.n_fits_
        report = FitReport(self.n_iterations, n_transitions=base.size, n_candidates=cand.shape[0])
        if self.exact:
            self._fit_exact(x, base, cand, starts, cand_base, seed, report)
        else:
            self._fit_fast(x, base, cand, starts, cand_base, seed, report)
        self.n_fits_ += 1
        report.seconds = time.perf_counter() - t0
        self.fit_report_ = report
        return self

    def _log(self, report: FitReport, best: np.ndarray) -> None:
        q = float(best.mean())
        if report.mean_best_q:
            prev = report.mean_best_q[-1]
            report.convergence.append((q - prev) ** 2 / prev**2 if prev != 0 else float("inf"))
        report.mean_best_q.append(q)

    def _fit_exact(self, x: np.ndarray, base: np.ndarray, cand: np.ndarray, starts: np.ndarray,
                   cand_base: np.ndarray, seed: int, report: FitReport) -> None:
        y = base.copy()  # Q⁰ = 0 (C⁰ = 0)
        model = None
        for _ in range(self.n_iterations):
            model = self._ensemble(seed).fit(x, y)
            best = _group_max(cand_base + _predict(model, FlatForest.from_sklearn(model), cand), starts)
            self._log(report, best)
            y = base + self.gamma * best
        self._model = model
        self.forest_ = FlatForest.from_sklearn(model)

    def _warm_targets(self, base: np.ndarray, cand: np.ndarray, starts: np.ndarray, cand_base: np.ndarray,
                      report: FitReport) -> np.ndarray:
        """y¹ from the previous fit's Q: its best values for old transitions, a predict for new ones."""
        if self._model is None or not self.warm_start:
            return base
        known = self._best.size
        if known > base.size:
            raise ValueError("experience shrank since the last fit: fit a new learner")
        first = starts[known] if known < base.size else cand.shape[0]
        new = _group_max(cand_base[first:] + _predict(self._model, self.forest_, cand[first:]),
                         starts[known:] - first) if first < cand.shape[0] else np.zeros(0)
        prev_best = np.concatenate([self._best, new])
        self._log(report, prev_best)
        return base + self.gamma * prev_best

    def _grow(self, x: np.ndarray, y: np.ndarray, cand: np.ndarray, seed: int) -> _Frozen:
        """Grow an ensemble on (x, y) and place every row and candidate in it."""
        model = self._ensemble(seed).fit(x, y)
        forest = FlatForest.from_sklearn(model)
        offsets = forest.roots[None, :]
        return _Frozen(model, forest, model.apply(x) + offsets, model.apply(cand) + offsets,
                       self._inbag_weights(model, x.shape[0]))

    def _fit_fast(self, x: np.ndarray, base: np.ndarray, cand: np.ndarray, starts: np.ndarray,
                  cand_base: np.ndarray, seed: int, report: FitReport) -> None:
        y = self._warm_targets(base, cand, starts, cand_base, report)
        k = self.n_iterations
        keep = (self._frozen is not None and self.warm_start and self.regrow_days > 1
                and self.n_fits_ % self.regrow_days != 0 and self._frozen.cand_leaf.shape[0] <= cand.shape[0])
        grow_at = set() if keep else set(
            np.unique(np.round(np.linspace(0, k - 1, max(1, min(self.regrow, k)))).astype(int)).tolist())
        frozen = self._frozen if keep else None
        if frozen is not None:  # yesterday's trees, with today's rows and candidates placed in them
            frozen.extend(x[frozen.train_leaf.shape[0]:], cand[frozen.cand_leaf.shape[0]:])
            b, a, has = frozen.maps()
            value = frozen.forest.value
        else:
            b = a = has = None
            value = np.zeros(0)
        for i in range(k):
            if i in grow_at:
                frozen = self._grow(x, y, cand, seed + 7919 * i)
                b, a, has = frozen.maps()
                value = frozen.forest.value  # the grown leaves already hold B @ y
            else:
                assert frozen is not None and b is not None
                value = np.where(has, b @ y, value)  # refresh the leaves only
            best = _group_max(cand_base + a @ value, starts)
            self._log(report, best)
            y = base + self.gamma * best
        assert frozen is not None
        self._best = best
        frozen.forest = FlatForest(**{**frozen.forest.arrays(), "value": value}, n_features=frozen.forest.n_features)
        self._frozen = frozen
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

    def q_function(self, case: Case) -> QFunction:
        """The fitted Q-function (its forest is the learner's own: copy it to keep a snapshot)."""
        if not hasattr(self, "forest_"):
            raise RuntimeError("FittedQIteration is not fitted")
        return QFunction(self.forest_, self.feature_names(case), self.residual, self.relative_action,
                         self.action_window, margin_for(self.deviation_margin, case), self.post_decision)

    def q_values(self, state: np.ndarray, n_min: int, n_max: int, rhat: np.ndarray | None = None,
                 greedy: int | None = None) -> np.ndarray:
        """Q(s, a) for a = n_min … n_max, all of them (for a residual learner, with r̂ of those actions)."""
        if not hasattr(self, "forest_"):
            raise RuntimeError("FittedQIteration is not fitted")
        q = QFunction(self.forest_, (), self.residual, self.relative_action)
        if self.residual and rhat is None:
            rhat = np.zeros(n_max - n_min + 1)
        return q.values(state, n_min, n_max, rhat, greedy)


def q_values(forest: FlatForest, state: np.ndarray, n_min: int, n_max: int) -> np.ndarray:
    """Q(s, a) for a = n_min … n_max of a plain Q-function (state and action as its only inputs)."""
    return QFunction(forest, ()).values(state, n_min, n_max)


def greedy_action(forest: FlatForest, state: np.ndarray, n_min: int, n_max: int) -> int:
    """argmax over the whole feasible set of a plain Q-function; ties to the smallest action."""
    return n_min + int(np.argmax(q_values(forest, state, n_min, n_max)))


class FQIPolicy(Policy):
    """Acts by exact argmax of a Q-function over H_t; explores ε of the time.

    Exploring is uniform over H_t (`explore="uniform"`, the paper's) or around the incumbent
    (`"incumbent"`): the action the Q-function would take (greedy's while there is none) plus a
    random offset of 1 … `explore_width` EVs either way, clipped into H_t. Its random generator is
    the run's `policy` stream `stream_key`, set by `reset`; a policy with a Q-function and ε = 0
    never draws from it. Without a Q-function and without exploring it acts like greedy (C ≡ 0).
    """

    name = "fqi"

    def __init__(self, q: QFunction | None = None, epsilon: float = 0.0, explore: str = "uniform",
                 explore_width: int = 2, stream_key: int = 1) -> None:
        if explore not in EXPLORATIONS:
            raise ValueError(f"unknown exploration {explore!r}; choose one of {', '.join(EXPLORATIONS)}")
        self.q = q
        self.epsilon = epsilon
        self.explore = explore
        self.explore_width = explore_width
        self.stream_key = stream_key
        self._stream = PolicyStream(stream_key)

    def reset(self, config: Config, case: Case) -> None:
        self._stream.reset(config)

    @property
    def generator(self) -> np.random.Generator:
        return self._stream.generator

    def incumbent(self, decision: Decision) -> int:
        """The action the current Q takes (greedy's without one)."""
        return decision.greedy_action if self.q is None else self.q.best(decision)

    def act(self, decision: Decision) -> int:
        lo, hi = decision.n_min, decision.n_max
        if self.explore == "uniform":
            if self.q is None or (self.epsilon > 0 and self.generator.random() < self.epsilon):
                return int(self.generator.integers(lo, hi + 1))
            return self.q.best(decision)
        return self.around(self.incumbent(decision), lo, hi)

    def around(self, a: int, lo: int, hi: int) -> int:
        """`a`, or ε of the time `a` moved by 1 … `explore_width` EVs either way, clipped into [lo, hi] = H_t: the
        incumbent-relative window. H_t holds every critical EV in every action (n_min, dispatch serves them
        first), so exploring never takes their power."""
        if self.epsilon > 0 and self.generator.random() < self.epsilon and hi > lo:
            w = max(1, int(self.explore_width))
            offset = int(self.generator.integers(1, w + 1)) * (1 if self.generator.random() < 0.5 else -1)
            a = min(max(a + offset, lo), hi)
        return a


def learner_params(text: str, what: str = "--params") -> dict:
    """`FittedQIteration` parameters from a JSON object (a benchmark's option): a list of features becomes the
    tuple the learner takes, `random_state` is dropped (the caller seeds). Anything else than an object of known
    parameter names is a ValueError that says, in one line, what `what` got wrong."""
    import json

    try:
        params = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{what} {text!r} is not JSON ({exc})") from None
    if not isinstance(params, dict):
        raise ValueError(f"{what} {text!r} is not a JSON object of learner parameters")
    params.pop("random_state", None)
    if isinstance(params.get("features"), list):
        params["features"] = tuple(params["features"])
    unknown = sorted(set(params) - set(FittedQIteration().get_params()))
    if unknown:
        raise ValueError(f"{what}: FittedQIteration has no parameter {', '.join(map(repr, unknown))}")
    return params


def load_policy(path: object, config: Config, case: Case) -> FQIPolicy:
    """A greedy FQI policy from a model file, checked against the case and its features."""
    from pathlib import Path

    from common.learn.qmodel import QModel

    model = QModel.load(Path(str(path)), case=case)
    return FQIPolicy(model.q_function(), epsilon=0.0)
