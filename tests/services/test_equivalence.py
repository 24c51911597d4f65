"""`evfleet up --speed 0` reproduces `evfleet simulate` exactly: same actions, rewards, files."""

from __future__ import annotations

import subprocess
import sys

import pytest

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.sim.results import write_summary, write_trace
from common.sim.simulator import simulate

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("case", list(Case), ids=lambda c: c.value)
def test_up_equals_simulate(case, tmp_path):
    days, seed, policy = 2, 3, "greedy"
    out = tmp_path / "up"
    proc = subprocess.run(
        [sys.executable, "-m", "services", "up", "--case", case.value, "--policy", policy, "--days", str(days),
         "--seed", str(seed), "--speed", "0", "--out", str(out)],
        capture_output=True, text=True, timeout=150,
    )
    assert proc.returncode == 0, proc.stderr + proc.stdout
    assert "under greedy" in proc.stdout  # the day table is printed
    config = Config().with_overrides(seed=seed, case=case.value)
    ref = simulate(config, make_policy(policy), days, case)
    write_summary(ref, config, tmp_path / "summary.json")
    write_trace(ref, tmp_path / "trace.csv")
    assert (out / "trace.csv").read_text() == (tmp_path / "trace.csv").read_text()
    assert (out / "summary.json").read_text() == (tmp_path / "summary.json").read_text()


def test_a_run_longer_than_the_flood_cap_equals_simulate(tmp_path):
    """8 days = 1,152 steps: more messages per key than one flood window allows, so every service must
    open a new window per step (a missed one starves the PV feed of ticks after step 1,000)."""
    from common.wire.guard import FLOOD_LIMIT

    days, seed, evs = 8, 4, 5
    assert days * 144 > FLOOD_LIMIT
    out = tmp_path / "up"
    proc = subprocess.run(
        [sys.executable, "-m", "services", "up", "--case", "pv", "--policy", "greedy", "--days", str(days),
         "--seed", str(seed), "--evs", str(evs), "--speed", "0", "--out", str(out)],
        capture_output=True, text=True, timeout=150,
    )
    assert proc.returncode == 0, proc.stderr + proc.stdout
    config = Config().with_overrides(seed=seed, case="pv").with_fleet_size(evs)
    ref = simulate(config, make_policy("greedy"), days, Case.pv)
    write_trace(ref, tmp_path / "trace.csv")
    assert (out / "trace.csv").read_text() == (tmp_path / "trace.csv").read_text()
    assert "rejected {}" in (out / "logs" / "aggregator.log").read_text()


def test_up_with_a_model_acts_on_it_as_simulate_does(tmp_path):
    """The aggregator acts on the model it is given: the same actions as `simulate --model`, and not greedy's
    (a model it could not use, or a decision that ignored the Q-function, would act like greedy)."""
    from common.learn.fqi import FittedQIteration, load_policy
    from common.learn.training import train

    trained = Config(seed=4).with_fleet_size(20)
    model = tmp_path / "model.npz"
    train(trained, Case.load, 8, FittedQIteration(n_estimators=20, random_state=4)).model.save(model)
    seed, out = 104, tmp_path / "up"  # held-out drivers
    proc = subprocess.run(
        [sys.executable, "-m", "services", "up", "--case", "load", "--model", str(model), "--days", "2", "--evs",
         "20", "--seed", str(seed), "--speed", "0", "--out", str(out)],
        capture_output=True, text=True, timeout=150,
    )
    assert proc.returncode == 0, proc.stderr + proc.stdout
    config = Config().with_overrides(seed=seed, case="load").with_fleet_size(20)
    ref = simulate(config, load_policy(model, config, Case.load), 2, Case.load)
    write_trace(ref, tmp_path / "trace.csv")
    assert (out / "trace.csv").read_text() == (tmp_path / "trace.csv").read_text()
    # Day 0 it acts as greedy does (−945 both); day 1 it leaves greedy's action on 10 trace steps and gains 13%
    # (−460 against −528).
    greedy = simulate(config, make_policy("greedy"), 2, Case.load)
    differ = int((ref.trace["action"] != greedy.trace["action"]).sum())
    assert differ >= 5 and ref.days[1].reward > greedy.days[1].reward, (differ, ref.days[1].reward,
                                                                         greedy.days[1].reward)
