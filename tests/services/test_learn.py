"""`--learn`: the durable experience store, the background refit and the lockstep ≡ `train()` run."""

from __future__ import annotations

import sqlite3
import subprocess
import sys

import numpy as np
import pytest

from common.control.state import all_feature_names, feature_names
from common.learn.experience import Observed
from common.learn.fqi import FittedQIteration
from common.learn.qmodel import QModel
from common.learn.training import OnlineTrainer, train
from common.model.config import Case, Config
from services.aggregator.core import Transition
from services.aggregator.learn import ExperienceStore, Learning, Refitter, StoreError

FEATURES = all_feature_names(Case.load)  # the default learner's


def _observed(rng: np.random.Generator) -> Observed:
    lo = int(rng.integers(0, 3))
    hi = lo + int(rng.integers(0, 5))
    return Observed(rng.random(len(FEATURES)), lo, hi, -rng.random(hi - lo + 1))


def _transition(day: int, step: int, rng: np.random.Generator) -> Transition:
    s = _observed(rng)
    return Transition(day, step, s, int(rng.integers(s.n_min, s.n_max + 1)), float(-rng.random()), _observed(rng))


def test_store_never_duplicates_and_reloads_bit_exact(tmp_path):
    path, cfg, rng = tmp_path / "exp.sqlite", Config(), np.random.default_rng(0)
    ts = [_transition(d, s, rng) for d in range(2) for s in range(3)]
    store = ExperienceStore(path, "site-a", cfg, Case.load, FEATURES)
    assert all(store.add(t) for t in ts[:4])
    store.close()
    # A restart replays some steps and carries on: nothing is duplicated.
    store = ExperienceStore(path, "site-a", cfg, Case.load, FEATURES)
    assert [store.add(t) for t in ts[2:]] == [False, False, True, True]
    assert store.count() == 6 and store.recorded_keys() == [(d, s) for d in range(2) for s in range(3)]
    exp = store.load()
    assert np.array_equal(exp.states, np.array([t.state.state for t in ts]))
    assert np.array_equal(exp.next_states, np.array([t.next_state.state for t in ts]))
    assert exp.rewards.tolist() == [t.reward for t in ts] and exp.actions.tolist() == [t.action for t in ts]
    # ... and what the residual learner needs: r̂(s, a), greedy's actions, r̂ over every H'
    assert exp.predicted.tolist() == [t.state.rhat_of(t.action) for t in ts]
    assert exp.greedy.tolist() == [t.state.greedy for t in ts]
    assert exp.next_greedy.tolist() == [t.next_state.greedy for t in ts]
    assert np.array_equal(exp.next_predicted, np.concatenate([t.next_state.rhat for t in ts]))
    assert store.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    store.close()
    with pytest.raises(StoreError):  # the same run for another case is refused
        ExperienceStore(path, "site-a", cfg, Case.pv, feature_names(Case.pv))
    with pytest.raises(StoreError, match="another configuration"):  # ... and for another configuration
        ExperienceStore(path, "site-a", cfg.with_overrides(seed=cfg.seed + 1), Case.load, FEATURES)
    other = ExperienceStore(path, "site-b", cfg, Case.load, FEATURES)  # another run, same file
    assert other.count() == 0
    other.close()


def test_background_refit_installs_q_without_blocking(tmp_path):
    cfg, rng = Config(), np.random.default_rng(1)
    trainer = OnlineTrainer(cfg, Case.load, FittedQIteration(n_estimators=3, n_iterations=3, n_jobs=1))
    for s in range(30):
        t = _transition(0, s, rng)
        trainer.record(t.state, t.action, t.reward, t.next_state)
    refitter = Refitter(trainer, tmp_path / "m.npz", sync=False, log=lambda m: None)
    try:
        refitter.request(1)  # returns at once; the loop may record more meanwhile
        t = _transition(1, 0, rng)
        trainer.record(t.state, t.action, t.reward, t.next_state)
        assert refitter.wait(timeout=60)
    finally:
        refitter.close(timeout=60)
    assert trainer.policy.q is not None and refitter.model is not None
    assert QModel.load(tmp_path / "m.npz").trained_days == 1


def test_learning_resumes_from_the_store(tmp_path):
    cfg, rng = Config(), np.random.default_rng(2)
    path = tmp_path / "exp.sqlite"

    def learning() -> Learning:
        return Learning(cfg, Case.load, FittedQIteration(n_estimators=3, n_iterations=3, n_jobs=1), path, "demo",
                        None, sync=True, log=lambda m: None)

    first = learning()
    ts = [_transition(0, s, rng) for s in range(cfg.time.controls_per_day)]
    try:
        for t in ts[:10]:
            first.on_transition(t)
    finally:
        first.close(timeout=60)
    again = learning()  # restart: the store's 10 rows are the experience; a replay adds nothing
    try:
        assert again.trainer.experience.n == 10 and again.trainer.policy.q is not None
        for t in ts[5:]:
            again.on_transition(t)  # the day's last step refits (sync) on all 72
        assert (again.recorded, again.replayed) == (62, 5)
        assert again.store.count() == 72 and again.refitter.reports[-1].n_transitions == 72
    finally:
        again.close(timeout=60)


@pytest.mark.slow
@pytest.mark.parametrize(("case", "days", "evs"), [(Case.load, 3, 20), (Case.pv, 2, 30)], ids=["load", "pv"])
def test_up_learn_in_lockstep_is_train(tmp_path, case, days, evs):
    out, seed = tmp_path / "up", 4
    proc = subprocess.run(
        [sys.executable, "-m", "services", "up", "--case", case.value, "--policy", "random", "--learn", "--days",
         str(days), "--evs", str(evs), "--seed", str(seed), "--speed", "0", "--trees", "5", "--iterations", "5",
         "--out", str(out)],
        capture_output=True, text=True, timeout=150,
    )
    assert proc.returncode == 0, proc.stderr + proc.stdout
    db = sqlite3.connect(out / "site.sqlite")
    try:
        rows = db.execute("SELECT day, step, action, reward, state, next_state, next_n_min, next_n_max, rhat, "
                          "next_rhat FROM transitions ORDER BY day, step").fetchall()
        assert db.execute("SELECT COUNT(DISTINCT day * 1000 + step) FROM transitions").fetchone()[0] == len(rows)
    finally:
        db.close()
    cpd = Config().time.controls_per_day
    assert len(rows) == days * cpd and [(r[0], r[1]) for r in rows] == [(d, s) for d in range(days) for s in range(cpd)]
    cfg = Config().with_overrides(seed=seed, case=case.value).with_fleet_size(evs)
    ref = train(cfg, case, days, FittedQIteration(n_estimators=5, n_iterations=5, random_state=seed))
    exp = ref.experience
    assert [r[2] for r in rows] == exp.actions.tolist()  # same actions, same rewards, bit for bit
    assert [r[3] for r in rows] == exp.rewards.tolist()
    assert np.array_equal(np.array([np.frombuffer(r[4]) for r in rows]), exp.states)
    assert np.array_equal(np.array([np.frombuffer(r[5]) for r in rows]), exp.next_states)
    assert [[r[6], r[7]] for r in rows] == exp.next_bounds.tolist()
    assert np.array_equal(np.concatenate([np.frombuffer(r[9]) for r in rows]), exp.next_predicted)
    model = QModel.load(out / "model.npz")  # the last refit is the in-process model
    assert model.trained_days == days
    assert all(np.array_equal(a, b) for a, b in zip(model.forest.arrays().values(),
                                                    ref.model.forest.arrays().values(), strict=True))


def test_lived_transitions_from_the_acks_of_a_killed_and_a_restarted_aggregator():
    from services.aggregator.learn import lived_transitions

    spd, spc, total = 8, 2, 16  # two days of 4 control steps
    first = [(1, 0), (2, 1), (3, 2), (4, 3), (5, 4), (6, 5)]  # killed after acking step 5: its last decision 4
    second = [(1, 10), (2, 11), (3, 12), (4, 13), (5, 14), (6, 15), (7, 16)]  # joined at 10, acked the close
    keys, maybe = lived_transitions(first + second, total, spd, spc)
    # the first lived 0→2 and 2→4; the second 10→12, 12→14, and 14→ the closing state
    assert keys == {(0, 0), (0, 1), (1, 1), (1, 2), (1, 3)}
    # 4→6 only if the first took the decision at 6 (storing 4's transition) before the SIGKILL, unacked
    assert maybe == {(0, 2)}
    assert lived_transitions(second, total, spd, spc) == ({(1, 1), (1, 2), (1, 3)}, set())  # no restart
