"""evfleet's learner: Q = r̂ + C, the action window, exploration around the incumbent (docs/design.md §7.6)."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.ensemble import ExtraTreesRegressor

from common.control.registry import make_policy
from common.learn.experience import Experience, Observed
from common.learn.forest import FlatForest
from common.learn.fqi import FittedQIteration, FQIPolicy, candidate_rows
from common.learn.qfunction import QFunction, window_bounds
from common.learn.training import OnlineTrainer, train
from common.model.config import Case, Config
from common.sim.simulator import FleetSim, simulate

GAMMA = 0.5
# The hand-solved chain of test_fqi: from 0 or 1, action 1 moves right at a cost of 1, action 0 goes back
# to 0 for free; state 2 is absorbing, pays 2 and allows only action 0. Q* with γ = 0.5:
Q_STAR = {(0, 0): 0.0, (0, 1): -0.5, (1, 0): 0.0, (1, 1): 1.0, (2, 0): 4.0}
H = {0: (0, 1), 1: (0, 1), 2: (0, 0)}
STEP = {(0, 0): (0, 0.0), (0, 1): (1, -1.0), (1, 0): (0, 0.0), (1, 1): (2, -1.0), (2, 0): (2, 2.0)}


def _chain(rhat) -> Experience:
    """The chain's transitions with r̂(s, a) = rhat(s, a) recorded, as the aggregator would record them."""
    exp = Experience(1)

    def observed(s: int) -> Observed:
        lo, hi = H[s]
        return Observed(np.array([float(s)]), lo, hi, np.array([rhat(s, a) for a in range(lo, hi + 1)]))

    for _ in range(30):
        for (s, a), (s2, r) in STEP.items():
            exp.add_observed(observed(s), a, r, observed(s2))
    return exp


@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("guess", ["exact", "zero", "wrong"])
def test_whatever_r_hat_the_fixed_point_is_q_star(exact, guess) -> None:
    """Q = r̂ + C satisfies the Bellman equation for any r̂: r̂ only moves what the trees must learn."""
    rhat = {"exact": lambda s, a: STEP[(s, a)][1], "zero": lambda s, a: 0.0,
            "wrong": lambda s, a: 7.0 * a - 3.0 * s}[guess]
    fqi = FittedQIteration(n_estimators=10, gamma=GAMMA, n_iterations=60, exact=exact, relative_action=False,
                           action_window=None, post_decision=False, max_features=1.0, regrow_days=1, random_state=3)
    exp = _chain(rhat)
    for _ in range(1 if exact else 4):
        fqi.fit(exp)
    for (s, a), q in Q_STAR.items():
        got = fqi.q_values(np.array([float(s)]), a, a, rhat=np.array([rhat(s, a)]))[0]
        assert got == pytest.approx(q, abs=1e-6)


def test_with_c_zero_the_policy_is_greedy() -> None:
    """A residual Q-function whose correction is 0 everywhere acts exactly like greedy, step for step."""
    cfg = Config(seed=5).with_fleet_size(15)
    n_features = len(FittedQIteration().feature_names(Case.load)) + 2
    model = ExtraTreesRegressor(n_estimators=2, random_state=0).fit(np.zeros((4, n_features)), np.zeros(4))
    zero = QFunction(FlatForest.from_sklearn(model), FittedQIteration().feature_names(Case.load), residual=True,
                     relative_action=True, window=8)
    a = simulate(cfg, FQIPolicy(zero), 2, Case.load)
    b = simulate(cfg, make_policy("greedy"), 2, Case.load)
    np.testing.assert_array_equal(a.trace["action"], b.trace["action"])
    assert a.days[-1].reward == b.days[-1].reward


def test_the_window_bounds_targets_and_actions() -> None:
    lo, hi = window_bounds(np.array([0, 5, 3]), np.array([30, 6, 3]), np.array([10, 5, 3]), 2)
    assert lo.tolist() == [8, 5, 3] and hi.tolist() == [12, 6, 3]
    cand, starts = candidate_rows(np.array([[1.0], [2.0]]), np.array([[8, 12], [5, 6]]), np.array([10, 5]))
    assert cand[:, 1].tolist() == [8, 9, 10, 11, 12, 5, 6] and cand[:, 2].tolist() == [-2, -1, 0, 1, 2, 0, 1]
    assert starts.tolist() == [0, 5]
    # the learner's model carries its window
    cfg = Config(seed=6).with_fleet_size(30)
    res = train(cfg, Case.load, 2, FittedQIteration(n_estimators=5, n_iterations=3, action_window=1, random_state=6))
    assert res.model.q_function().window == 1
    # acting: a Q that rises with a − a_greedy wants the top of H; the window holds it to greedy + 1
    names = FittedQIteration().feature_names(Case.load)
    offsets = np.arange(-40, 41, dtype=float)
    rows = np.zeros((offsets.size, len(names) + 2))
    rows[:, -1] = offsets  # only a − a_greedy varies: the tree splits on it alone
    tree = FlatForest.from_sklearn(ExtraTreesRegressor(n_estimators=1, max_features=1.0, random_state=0)
                                   .fit(rows, offsets))
    windowed = FQIPolicy(QFunction(tree, names, relative_action=True, window=1))
    unbounded = FQIPolicy(QFunction(tree, names, relative_action=True, window=None))
    sim = FleetSim(cfg.with_overrides(seed=106), Case.load)
    d = sim.reset()
    moved = far = 0
    for _ in range(72):
        a, g = windowed.act(d), d.greedy_action
        assert a == min(d.n_max, g + 1)
        moved += a != g
        far += unbounded.act(d) == d.n_max > g + 1  # without the window it goes to the top of H
        d, _, _ = sim.step(a)
    assert moved > 10 and far > 10


def test_the_residual_targets_use_r_hat_of_the_window_only() -> None:
    """The learner's candidate base is r̂ of exactly the kept actions of each H' (not shifted, not all of H')."""
    exp = Experience(1)
    s = Observed(np.array([0.0]), 0, 4, np.array([0.0, -1.0, -4.0, -9.0, -16.0]))
    s2 = Observed(np.array([1.0]), 2, 9, -np.square(np.arange(2, 10) - 6.0))  # greedy at 6
    exp.add_observed(s, 1, -1.5, s2)
    fqi = FittedQIteration(action_window=2, relative_action=True, post_decision=False)
    x, base, cand, _, cand_base = fqi._inputs(exp)
    assert base.tolist() == [-1.5 - (-1.0)] and x[0].tolist() == [0.0, 1.0, 1.0]  # a − a_greedy(s) = 1 − 0
    assert cand[:, 1].tolist() == [4, 5, 6, 7, 8]
    assert cand_base.tolist() == (-np.square(np.arange(4, 9) - 6.0)).tolist()


def test_post_decision_rows_are_the_same_for_fitting_and_acting() -> None:
    """The energy of the action and what it leaves of need, room and due energy: in the fitted rows and in the
    rows a decision is read with, computed by one function from the same prediction."""
    cfg = Config(seed=12).with_fleet_size(30)
    sim = FleetSim(cfg, Case.load)
    d = sim.reset()
    for _ in range(20):  # 06:40: EVs with energy due before they leave
        d, _, _ = sim.step(d.greedy_action)
    fqi = FittedQIteration(random_state=0)
    names = fqi.feature_names(Case.load)
    s = Observed.of(d, names)
    np.testing.assert_allclose(s.energy, d.predicted_fleet_kw[d.n_min : d.n_max + 1].sum(axis=1) / 6.0)
    exp = Experience(len(names), features=names)
    a = min(d.n_max, d.greedy_action + 2)  # an action that delivers energy
    exp.add_observed(s, a, -1.0, s)
    x, _, cand, starts, _ = fqi._inputs(exp)
    post = sorted(names.index(n) for n in ("need_kwh", "room_kwh", "due_1h_kwh", "due_2h_kwh", "due_4h_kwh",
                                           "due_block_kwh"))
    e = s.energy_of(a)
    assert x[0, len(names) + 2] == pytest.approx(e)  # after a and a − a_greedy
    np.testing.assert_allclose(x[0, len(names) + 3:], np.maximum(0.0, s.state[post] - e))
    assert e > 0 and s.state[names.index("need_kwh")] > 0  # a case where the post-decision value moves
    # acting builds the very same rows
    model = ExtraTreesRegressor(n_estimators=3, random_state=0).fit(cand, np.arange(cand.shape[0], dtype=float))
    q = QFunction(FlatForest.from_sklearn(model), names, residual=False, relative_action=True, window=8,
                  post_decision=True)
    lo, values = q.of(d)
    np.testing.assert_allclose(values, FlatForest.from_sklearn(model).predict(cand))
    assert lo == cand[0, len(names)] and starts.tolist() == [0]


@pytest.mark.parametrize("width", [1, 3])
def test_exploring_around_the_incumbent_stays_near_it(width) -> None:
    cfg = Config(seed=8).with_fleet_size(40)
    sim = FleetSim(cfg, Case.load)
    policy = FQIPolicy(None, epsilon=1.0, explore="incumbent", explore_width=width)
    policy.reset(cfg, Case.load)
    uniform = FQIPolicy(None, epsilon=1.0, explore="uniform")
    uniform.reset(cfg, Case.load)
    d = sim.reset()
    offsets, far = [], 0
    for _ in range(72):
        a = policy.act(d)
        g = d.greedy_action
        assert d.n_min <= a <= d.n_max and abs(a - g) <= width
        if d.n_min <= g - width and g + width <= d.n_max:  # away from the edges of H: no clip
            offsets.append(a - g)
            far += abs(uniform.act(d) - g) > width  # the paper's exploration lands far from greedy
        d, _, _ = sim.step(a)
    assert set(offsets) >= {-width, width} and 0 not in offsets  # every exploring step moves
    assert far > len(offsets) / 2


def test_day_zero_of_evfleet_s_learner_is_greedy_plus_offsets_and_the_paper_s_is_random() -> None:
    cfg = Config(seed=9).with_fleet_size(20)
    ours = OnlineTrainer(cfg, Case.load, FittedQIteration(explore_width=2))
    paper = OnlineTrainer(cfg, Case.load, FittedQIteration.paper())
    assert ours.policy.explore == "incumbent" and paper.policy.explore == "uniform"
    assert paper.features == ("t", "n_min", "n_max", "T", "Fr_ave", "Fr_2", "Fr_5", "Fr_10")
    assert FittedQIteration.paper().get_params()["regressor"] == "random_forest"


def test_leaf_refresh_is_exact_with_the_residual_base() -> None:
    """After K = 2 the leaves hold the in-bag mean of y² = (r − r̂) + γ max (r̂' + C¹) per leaf."""
    rng = np.random.default_rng(0)
    exp = Experience(2)
    for _ in range(300):
        lo = int(rng.integers(0, 3))
        s = Observed(rng.random(2), 0, 4, rng.normal(size=5))
        s2 = Observed(rng.random(2), lo, lo + 3, rng.normal(size=4))
        exp.add_observed(s, int(rng.integers(0, 5)), float(rng.normal()), s2)
    fqi = FittedQIteration(n_estimators=6, gamma=0.9, n_iterations=2, min_samples_leaf=5, action_window=None,
                           max_features=1.0, random_state=4)
    fqi.fit(exp)
    x, base, cand, starts, cand_base = fqi._inputs(exp)
    grown = ExtraTreesRegressor(n_estimators=6, min_samples_leaf=5, max_features=1.0, random_state=4).fit(x, base)
    y2 = base + 0.9 * np.maximum.reduceat(cand_base + grown.predict(cand), starts)
    leaves = grown.apply(x)
    for t in range(len(grown.estimators_)):
        for leaf in np.unique(leaves[:, t]):
            m = leaves[:, t] == leaf
            assert fqi.forest_.value[fqi.forest_.roots[t] + leaf] == pytest.approx(y2[m].mean(), rel=1e-9)


def test_experience_copy_is_independent() -> None:
    exp = _chain(lambda s, a: -a)
    snap = exp.copy()
    exp.add(np.array([9.0]), 0, 0.0, np.array([9.0]), 0, 2, next_rhat=np.ones(3))
    assert snap.n == exp.n - 1 and snap.next_predicted.size == exp.next_predicted.size - 3
    np.testing.assert_array_equal(snap.next_predicted, exp.next_predicted[: snap.next_predicted.size])
