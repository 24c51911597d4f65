"""Fitted Q-iteration: a hand-solved MDP, feasible sets, the fast refresh, schedule, persistence."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from sklearn.ensemble import ExtraTreesRegressor, RandomForestRegressor

from common.control.state import all_feature_names, feature_names
from common.learn.experience import Experience
from common.learn.forest import FlatForest
from common.learn.fqi import FittedQIteration, candidate_rows, epsilon, greedy_action, q_values
from common.learn.qmodel import ModelError, QModel
from common.learn.training import evaluate, train
from common.model.config import Case, Config

GAMMA = 0.5
# the paper's Q, read as the paper does
PLAIN = dict(residual=False, relative_action=False, action_window=None, post_decision=False, max_features=1.0,
             regrow_days=1)
# A three-state chain, one state feature. From 0 or 1, action 1 moves right at a cost of 1, action 0
# goes back to 0 for free; state 2 is absorbing, pays 2 per step and allows only action 0.
# Hand-solved with γ = 0.5: V(2) = 2/(1−γ) = 4; Q(1,1) = −1 + γ·4 = 1; Q(1,0) = γ·V(0);
# V(0) = max(γ·V(0), −1 + γ·V(1)) = 0, so Q(0,0) = 0, Q(0,1) = −1 + γ·1 = −0.5, Q(1,0) = 0.
Q_STAR = {(0, 0): 0.0, (0, 1): -0.5, (1, 0): 0.0, (1, 1): 1.0, (2, 0): 4.0}
H = {0: (0, 1), 1: (0, 1), 2: (0, 0)}
STEP = {(0, 0): (0, 0.0), (0, 1): (1, -1.0), (1, 0): (0, 0.0), (1, 1): (2, -1.0), (2, 0): (2, 2.0)}


def _chain(extra: list[tuple[int, int, float, int]] = ()) -> Experience:
    exp = Experience(1)
    rows = [(s, a, r, s2) for (s, a), (s2, r) in STEP.items()] + list(extra)
    for s, a, r, s2 in rows * 30:  # enough copies that every bootstrap sample holds every pair
        exp.add(np.array([float(s)]), a, r, np.array([float(s2)]), *H[s2])
    return exp


@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("regressor", ["extra_trees", "random_forest"])
def test_converges_to_the_hand_solved_q(exact, regressor) -> None:
    fqi = FittedQIteration(regressor=regressor, n_estimators=10, gamma=GAMMA, n_iterations=60, exact=exact,
                           random_state=3, **PLAIN)
    # The fast learner grows its trees once per fit, on targets from the Q it starts with; the
    # first fit's trees only see r, so it needs a few fits (days) to settle on the structure of Q*.
    for _ in range(1 if exact else 4):
        report = fqi.fit(_chain()).fit_report_
    for (s, a), q in Q_STAR.items():
        assert fqi.q_values(np.array([float(s)]), a, a)[0] == pytest.approx(q, abs=1e-6)
    assert greedy_action(fqi.forest_, np.array([0.0]), 0, 1) == 0
    assert greedy_action(fqi.forest_, np.array([1.0]), 0, 1) == 1
    assert report.convergence[-1] < 1e-12 and len(report.mean_best_q) >= 60


def test_scikit_learn_conventions_fit_returns_self_params_round_trip_fitted_attributes_after_fit() -> None:
    from sklearn.base import clone
    from sklearn.utils.estimator_checks import check_no_attributes_set_in_init

    fqi = FittedQIteration(n_estimators=3, gamma=GAMMA, n_iterations=4, random_state=2, **PLAIN)
    check_no_attributes_set_in_init("FittedQIteration", fqi)  # scikit-learn's own check: only parameters in __init__
    assert not hasattr(fqi, "forest_") and not hasattr(fqi, "fit_report_")
    with pytest.raises(RuntimeError, match="not fitted"):
        fqi.q_values(np.array([0.0]), 0, 1)
    twin = clone(fqi)  # a new learner from get_params alone
    assert twin.get_params() == fqi.get_params() and twin is not fqi
    assert fqi.set_params(n_iterations=6, gamma=0.4) is fqi and (fqi.n_iterations, fqi.gamma) == (6, 0.4)
    with pytest.raises(ValueError, match="no parameter 'trees'"):
        fqi.set_params(trees=5)
    assert fqi.fit(_chain()) is fqi and fqi.n_fits_ == 1 and fqi.fit_report_.n_transitions == 5 * 30
    assert set(fqi.model_params()) <= set(fqi.get_params()) and "n_jobs" not in fqi.model_params()


def test_warm_start_reaches_the_same_fixed_point_in_fewer_iterations() -> None:
    fqi = FittedQIteration(n_estimators=5, gamma=GAMMA, n_iterations=60, random_state=1, **PLAIN)
    fqi.fit(_chain())
    fqi.n_iterations = 3  # the next day starts from the fixed point: 3 iterations keep it
    fqi.fit(_chain())
    for (s, a), q in Q_STAR.items():
        assert fqi.q_values(np.array([float(s)]), a, a)[0] == pytest.approx(q, abs=1e-6)


def test_infeasible_action_never_chosen_nor_in_a_target() -> None:
    # Action 1 in state 2 pays 100 and is in the data, but H(2) = {0}: it must not leak.
    exp = _chain(extra=[(2, 1, 100.0, 2)])
    for exact in (False, True):
        fqi = FittedQIteration(n_estimators=10, gamma=GAMMA, n_iterations=60, exact=exact, random_state=0, **PLAIN)
        for _ in range(1 if exact else 4):
            fqi.fit(exp)
        assert fqi.q_values(np.array([2.0]), 1, 1)[0] == pytest.approx(100 + GAMMA * 4.0, abs=1e-6)
        assert fqi.q_values(np.array([1.0]), 1, 1)[0] == pytest.approx(1.0, abs=1e-6)  # not −1 + γ·102
        assert greedy_action(fqi.forest_, np.array([2.0]), 0, 0) == 0
    # acting only ever looks at H_t
    q = q_values(fqi.forest_, np.array([2.0]), 0, 1)
    assert q[1] > q[0] and greedy_action(fqi.forest_, np.array([2.0]), 0, 0) == 0


def test_candidate_rows_cover_exactly_h_prime() -> None:
    cand, starts = candidate_rows(np.array([[10.0], [20.0], [30.0]]), np.array([[2, 4], [0, 0], [5, 6]]))
    assert starts.tolist() == [0, 3, 4]
    assert cand.tolist() == [[10, 2], [10, 3], [10, 4], [20, 0], [30, 5], [30, 6]]
    with pytest.raises(ValueError):
        candidate_rows(np.array([[1.0]]), np.array([[3, 2]]))


@pytest.mark.parametrize("cls", [ExtraTreesRegressor, RandomForestRegressor])
def test_leaf_refresh_is_exact_for_the_structure(cls) -> None:
    # After K = 2 the leaves must hold the in-bag mean of y² = r + γ max Q¹(s', H') per leaf.
    rng = np.random.default_rng(0)
    exp = Experience(2)
    for _ in range(300):
        s, s2 = rng.random(2), rng.random(2)
        lo = int(rng.integers(0, 3))
        exp.add(s, int(rng.integers(0, 5)), float(rng.normal()), s2, lo, lo + int(rng.integers(0, 4)))
    name = "extra_trees" if cls is ExtraTreesRegressor else "random_forest"
    fqi = FittedQIteration(regressor=name, n_estimators=8, gamma=0.9, n_iterations=2, min_samples_leaf=5,
                           random_state=4, **PLAIN)
    fqi.fit(exp)
    x = np.column_stack([exp.states, exp.actions])
    cand, starts = candidate_rows(exp.next_states, exp.next_bounds)
    grown = cls(n_estimators=8, min_samples_leaf=5, max_features=1.0, random_state=4).fit(x, exp.rewards)
    y2 = exp.rewards + 0.9 * np.maximum.reduceat(grown.predict(cand), starts)
    weights = FittedQIteration._inbag_weights(grown, x.shape[0])
    leaves = grown.apply(x)
    for t in range(len(grown.estimators_)):
        lo = fqi.forest_.roots[t]
        for leaf in np.unique(leaves[:, t]):
            m = leaves[:, t] == leaf
            w = weights[m, t]
            if w.sum() > 0:
                assert fqi.forest_.value[lo + leaf] == pytest.approx(np.sum(w * y2[m]) / w.sum(), rel=1e-9)


def test_flat_forest_predicts_like_scikit_learn() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(size=(400, 4)) * [1, 100, 1e4, 0.01]
    y = x[:, 0] + np.sin(x[:, 1]) + rng.normal(size=400)
    model = ExtraTreesRegressor(n_estimators=7, random_state=0).fit(x, y)
    flat = FlatForest.from_sklearn(model)
    probe = np.vstack([x, rng.normal(size=(200, 4)) * [1, 100, 1e4, 0.01]])
    np.testing.assert_allclose(flat.predict(probe), model.predict(probe), rtol=1e-12)


def test_epsilon_schedule() -> None:
    assert epsilon(0) == 1.0
    assert epsilon(1) == pytest.approx(0.975)
    assert epsilon(20) == pytest.approx(0.5)
    assert epsilon(38) == pytest.approx(0.05) and epsilon(75) == 0.05
    assert epsilon(10, eps0=0.2, c0=0.1) == 0.2


def _small() -> Config:
    return Config(seed=2).with_fleet_size(12)


def test_training_is_deterministic_per_seed() -> None:
    a = train(_small(), Case.load, 3, FittedQIteration(n_estimators=5, n_iterations=5, random_state=2))
    b = train(_small(), Case.load, 3, FittedQIteration(n_estimators=5, n_iterations=5, random_state=2))
    c = train(_small().with_overrides(seed=3), Case.load, 3,
              FittedQIteration(n_estimators=5, n_iterations=5, random_state=3))
    assert a.model.forest.digest() == b.model.forest.digest()
    assert [e.reward for e in a.log] == [e.reward for e in b.log]
    assert a.model.forest.digest() != c.model.forest.digest()
    assert [e.n_transitions for e in a.log] == [72, 144, 216]
    assert a.log[0].epsilon == 1.0 and a.log[2].epsilon == pytest.approx(0.95)


def test_short_training_beats_greedy_and_the_day_zero_random_policy() -> None:
    # Eight days on 20 EVs: on three held-out days the learner is 11% better than greedy (−485 against −543 a
    # day; random −21,455). Acting like greedy, or at random, fails it.
    cfg = Config(seed=4).with_fleet_size(20)
    result = train(cfg, Case.load, 8, FittedQIteration(n_estimators=20, random_state=4), snapshot_days=(0,))
    held_out = cfg.with_overrides(seed=104)
    days = evaluate(held_out, Case.load, result.model, 3)
    fqi = np.mean([d.reward for d in days])
    greedy = np.mean([d.reward for d in evaluate(held_out, Case.load, None, 3, "greedy")])
    rand = np.mean([d.reward for d in evaluate(held_out, Case.load, None, 3, "random")])
    assert fqi > greedy + 0.05 * abs(greedy) and greedy > rand
    assert all(d.deadline_misses == 0 for d in days)


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> Path:
    cfg = _small()
    result = train(cfg, Case.load, 2, FittedQIteration(n_estimators=4, n_iterations=3, random_state=0))
    path = tmp_path_factory.mktemp("m") / "model.npz"
    result.model.save(path)
    return path


def test_model_round_trip(saved) -> None:
    m = QModel.load(saved, Case.load, all_feature_names(Case.load))
    assert m.case is Case.load and m.features == all_feature_names(Case.load)
    assert m.learner["residual"] and m.q_function().residual and m.q_function().window == 8
    assert m.config_digest == _small().digest() and m.trained_days == 2
    assert {"numpy", "scikit-learn", "evfleet"} <= set(m.versions)
    again = saved.with_name("again.npz")
    m.save(again)
    m2 = QModel.load(again)
    x = np.random.default_rng(0).random((50, m.forest.n_features)) * 100
    np.testing.assert_array_equal(m.forest.predict(x), m2.forest.predict(x))


def test_model_for_another_case_or_features_is_refused(saved) -> None:
    with pytest.raises(ModelError, match="trained for the load case, not pv"):
        QModel.load(saved, Case.pv)
    with pytest.raises(ModelError, match="state features"):
        QModel.load(saved, Case.load, feature_names(Case.pv))


def _rewrite(src: Path, dst: Path, change) -> None:
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k].copy() for k in z.files}
    change(arrays)
    np.savez(dst, **arrays)


def test_tampered_or_corrupt_files_are_refused(saved, tmp_path) -> None:
    def bump_leaf(a):
        a["value"][np.flatnonzero(a["feature"] < 0)[0]] += 1.0

    def bad_child(a):
        a["left"][0] = 10**9

    def bad_meta(a):
        a["meta"] = np.array("{not json")

    def other_format(a):
        meta = json.loads(str(a["meta"]))
        meta["format"] = "something else"
        a["meta"] = np.array(json.dumps(meta))

    for change, needle in [(bump_leaf, "tampered"), (bad_child, "corrupt|tampered"),
                           (bad_meta, "not a readable"), (other_format, "not an evfleet model")]:
        p = tmp_path / f"{change.__name__}.npz"
        _rewrite(saved, p, change)
        with pytest.raises(ModelError, match=needle):
            QModel.load(p, Case.load)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"\x00garbage" * 100)
    truncated = tmp_path / "trunc.npz"
    truncated.write_bytes(saved.read_bytes()[:200])
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, meta=np.array([{"a": 1}], dtype=object), feature=np.zeros(1), threshold=np.zeros(1),
             left=np.zeros(1), right=np.zeros(1), value=np.zeros(1), roots=np.zeros(1))
    for p in (junk, truncated, pickled, tmp_path / "missing.npz"):
        with pytest.raises(ModelError) as exc:
            QModel.load(p, Case.load)
        assert "\n" not in str(exc.value)


def test_cli_train_then_simulate(tmp_path, cli) -> None:
    # In process (tests/conftest.py `cli`): the console entry point's code, without four interpreters' imports.
    out = tmp_path / "m"
    r = cli("train", "--case", "ramp", "--days", "2", "--evs", "10", "--trees", "5", "--out", str(out))
    assert r.code == 0, r.err
    for f in ("model.npz", "training_log.csv", "training.png", "snapshots/day_000.npz"):
        assert (out / f).stat().st_size > 0
    log = (out / "training_log.csv").read_text().splitlines()
    assert log[0].startswith("day,epsilon,reward") and len(log) == 3
    sim = cli("simulate", "--case", "ramp", "--model", str(out / "model.npz"), "--evs", "10", "--days", "1",
              "--out", str(tmp_path / "s"))
    assert sim.code == 0, sim.err
    assert json.loads((tmp_path / "s" / "summary.json").read_text())["policy"] == "fqi"
    wrong = cli("simulate", "--case", "pv", "--model", str(out / "model.npz"), "--out", str(tmp_path / "w"))
    assert wrong.code == 2
    assert wrong.err.strip().endswith("the model was trained for the ramp case, not pv")
    assert len(wrong.err.strip().splitlines()) == 1
    nomodel = cli("simulate", "--policy", "fqi", "--out", str(tmp_path / "n"))
    assert nomodel.code == 2 and "--model" in nomodel.err


def test_the_spurious_parallel_warning_is_dropped_and_every_other_shown() -> None:
    # In a process of its own: pytest shows warnings through a hook of its own while a test runs.
    import subprocess
    import sys
    from pathlib import Path

    code = ("import warnings, common.learn.fqi as f; warnings.warn(f.SPURIOUS_PARALLEL_WARNING + ' to make it', "
            "UserWarning); f.drop_spurious_parallel_warning(); warnings.warn('a real one', UserWarning)")
    r = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[2], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "a real one" in r.stderr and "sklearn.utils.parallel.delayed" not in r.stderr
