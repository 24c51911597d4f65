"""`common.yardstick.run` / `report` and `evfleet evaluate`: same days for every policy, the oracle bound, the files."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from common.control.registry import make_policy
from common.learn.fqi import FittedQIteration, FQIPolicy
from common.learn.training import train
from common.model.config import Case, Config
from common.yardstick.run import WARMUP_DAYS, evaluate_policies, on_off_multiple, run_policy, share_of_oracle
from common.yardstick.tables import format_markdown, write_evaluation
from services.cli import main

TINY = Config(seed=21).with_fleet_size(8)


@pytest.fixture(scope="module")
def tiny_model():
    # Four days: enough that it acts on its own (a two-day model acted exactly like greedy on these days, so
    # an evaluation that dropped it for greedy went unnoticed).
    learner = FittedQIteration(n_estimators=10, random_state=21)
    return train(TINY, Case.load, 4, learner).model


@pytest.mark.parametrize("case", [Case.load, Case.ramp, Case.pv])
def test_no_policy_beats_the_continuous_oracle_on_the_same_days(case, tiny_model) -> None:
    cfg = TINY.with_overrides(seed=1021)
    policies = {"fqi": FQIPolicy(tiny_model.q_function())} if case is Case.load else {}
    ev = evaluate_policies(cfg, case, 2, policies)
    names = [r.name for r in ev.rows]
    assert names[:3] == ["oracle", "oracle_on_off", "oracle_on_off_schedule"]
    assert {"mpc", "greedy", "uncontrolled", "latest", "random"} <= set(names)
    assert ("fqi" in names) == (case is Case.load)
    oracle = ev.runs["oracle"]
    tol = 1e-6 * max(1.0, abs(oracle.horizon_reward))
    for name, run in ev.runs.items():
        assert run.reward.shape == (2,), name
        assert run.horizon_reward <= oracle.horizon_reward + tol, name  # the bound, whole horizon
        assert run.total_reward <= oracle.total_reward + tol, name  # and on the reported days
        assert run.fleet_kw.size == 2 * cfg.time.steps_per_day
        np.testing.assert_allclose(run.signal_kw, oracle.signal_kw)  # the same days for every policy
    assert not ev.bound_violations and not ev.beats_oracle_on_reported_days
    assert ev.oracle_on_off_gap is not None and ev.oracle_on_off_gap >= -tol
    # The on/off bound: the program's optimum (proved: the LP is integral), its own fleet of P per EV on
    bound, replay = ev.runs["oracle_on_off"], ev.runs["oracle_on_off_schedule"]
    assert ev.on_off_bound["mip_gap"] == 0.0 and ev.on_off_bound["status"] == "optimal"
    assert bound.horizon_reward == ev.on_off_bound["objective"] and not bound.simulated
    assert bound.horizon_reward == pytest.approx(oracle.horizon_reward - ev.oracle_on_off_gap)
    assert np.allclose(bound.fleet_kw / cfg.fleet.charge_power_kw, np.round(bound.fleet_kw / cfg.fleet.charge_power_kw))
    from common.model.rewards import reward

    own = reward(case, bound.fleet_kw, bound.signal_kw).reshape(2, -1).sum(axis=1)
    np.testing.assert_allclose(bound.reward, own, rtol=1e-9, atol=1e-9)  # its figures, not the replay's
    loss = ev.on_off_bound["replay"]
    assert loss["model_reward"] == pytest.approx(bound.total_reward)
    assert loss["replay_reward"] == pytest.approx(replay.total_reward)
    differ = np.abs(bound.fleet_kw - replay.fleet_kw) > 1e-9
    assert loss["short_steps"] == int(differ.sum()) and np.all(bound.fleet_kw[differ] > replay.fleet_kw[differ])
    best = ev.on_off_bound["objective_bound"]
    above = [n for n, r in ev.runs.items() if n not in ("oracle", "oracle_on_off") and r.horizon_reward > best + tol]
    assert ev.above_on_off_bound == above
    assert ("Above the on/off bound over the horizon: " + ", ".join(above) in format_markdown(ev)) == bool(above)
    rows = {r.name: r for r in ev.rows}
    if case is Case.pv:
        assert rows["oracle"].share_of_oracle == pytest.approx(1.0)
        assert all(r.share_of_oracle <= 1.0 + 1e-9 for r in ev.rows)
        assert 0.0 <= rows["greedy"].pv_utilisation_mean <= 1.0
        assert all(r.on_off_multiple is None for r in ev.rows)
    else:
        # the continuous oracle's error is ≈ 0: the multiple is of the on/off bound's error, not the replay's
        assert all(r.share_of_oracle is None for r in ev.rows)
        assert rows["oracle_on_off"].on_off_multiple == pytest.approx(1.0)
        assert rows["greedy"].on_off_multiple == pytest.approx(ev.runs["greedy"].total_reward / bound.total_reward)
        assert rows["oracle_on_off_schedule"].on_off_multiple == pytest.approx(replay.total_reward /
                                                                               bound.total_reward)
        assert rows["latest"].on_off_multiple >= rows["greedy"].on_off_multiple
        assert rows["latest"].reward_mean <= rows["greedy"].reward_mean
    # paired against greedy on the same days
    greedy = ev.runs["greedy"]
    for name, r in rows.items():
        diff = (ev.runs[name].pv_utilisation - greedy.pv_utilisation) if case is Case.pv else (
            ev.runs[name].reward - greedy.reward)
        assert r.vs_greedy_mean == pytest.approx(float(np.mean(diff))), name
    assert rows["greedy"].vs_greedy_mean == 0.0 and rows["mpc"].decision_ms > 0
    if case is Case.load:  # the model's own decisions: not greedy's (−480), nor random's (−545 against −3,103)
        assert not np.array_equal(ev.runs["fqi"].reward, greedy.reward)
        assert rows["fqi"].reward_mean > 0.5 * rows["random"].reward_mean
    assert rows["latest"].forced_per_day > 0 and rows["oracle"].forced_per_day is None


def test_results_md_puts_the_bounds_apart_sorts_the_contenders_names_ties_and_times_every_decision() -> None:
    from common.yardstick.tables import BOUND_ROWS, is_tie, split_rows

    ev = evaluate_policies(TINY.with_overrides(seed=1021), Case.load, 2, {})
    md = format_markdown(ev)
    bounds_at, contenders_at = md.index("**Bounds**"), md.index("**Contenders**")
    table = md[contenders_at:].split("\n\n")[1].splitlines()[2:]  # the contenders' rows, in their order
    names = [line.split("|")[1].strip() for line in table]
    rewards = {r.name: r.reward_mean for r in ev.rows}
    assert bounds_at < contenders_at and not set(names) & set(BOUND_ROWS)
    assert names == sorted(names, key=lambda n: -rewards[n]) and set(names) == set(rewards) - set(BOUND_ROWS)
    assert [r.name for r in split_rows(ev)[0]] == list(BOUND_ROWS)
    rows = {r.name: r for r in ev.rows}
    for line, name in zip(table, names, strict=True):  # a tie is said exactly when the difference is in its noise
        r = rows[name]
        tie = name != "greedy" and is_tie(r.vs_greedy_mean, r.vs_greedy_std, 2)
        assert ("(tie)" in line) == tie, line
        assert r.decision_ms is not None and r.decision_ms >= 0.0, name  # every contender's decision is timed
    assert rows["oracle"].decision_ms is None
    assert is_tie(5.0, 10.0, 4) and not is_tie(11.0, 10.0, 4) and is_tie(0.0, 0.0, 1)


def test_run_policy_reports_the_days_after_the_warm_up_and_each_evs_soc() -> None:
    run = run_policy(TINY, Case.ramp, make_policy("uncontrolled"), 2)
    spc = TINY.time.controls_per_day
    assert run.soc.shape == (2 * spc, 8)
    assert np.all((run.soc >= 0) & (run.soc <= 1))
    assert run.soc.max() == pytest.approx(1.0)  # uncontrolled fills every EV
    direct = __import__("common.sim.simulator", fromlist=["simulate"]).simulate(TINY, make_policy("uncontrolled"), 3,
                                                                             Case.ramp)
    np.testing.assert_allclose(run.reward, [d.reward for d in direct.days[WARMUP_DAYS:]])
    assert run.horizon_reward == pytest.approx(sum(d.reward for d in direct.days))
    assert share_of_oracle(run, run) is None  # tracking: no ratio to the continuous oracle
    assert on_off_multiple(run, run) == pytest.approx(1.0)
    perfect = dataclasses.replace(run, reward=np.full(2, -1e-12))  # a schedule with no tracking error
    assert on_off_multiple(run, perfect) is None


def test_write_evaluation_writes_results_and_figures(tmp_path) -> None:
    ev = evaluate_policies(TINY.with_overrides(seed=5), Case.pv, 1, baselines=("greedy", "latest"), on_off=False)
    paths = write_evaluation(ev, tmp_path)
    assert {p.name for p in paths} == {"results.json", "results.md", "power_day.png", "soc_ev.png",
                                       "three_days.png"}
    assert all(p.stat().st_size > 0 for p in paths)
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["case"] == "pv" and data["days"] == 1 and data["warmup_days"] == 1
    assert [p["name"] for p in data["policies"]] == ["oracle", "greedy", "latest"]
    md = (tmp_path / "results.md").read_text()
    assert "| greedy |" in md and "PV utilisation" in md and "Bound check" in md and "OK" in md
    assert md == format_markdown(ev)


def test_cli_evaluate_end_to_end_and_refuses_the_training_days(tmp_path, tiny_model, capsys) -> None:
    model = tmp_path / "model.npz"
    tiny_model.save(model)
    out = tmp_path / "eval"
    args = ["evaluate", "--case", "load", "--model", str(model), "--days", "1", "--evs", "8", "--out", str(out)]
    with pytest.raises(SystemExit) as exc:
        main([*args, "--seed", "7"])
    assert exc.value.code == 0
    data = json.loads((out / "results.json").read_text())
    assert data["seed"] == 7
    names = [p["name"] for p in data["policies"]]
    assert names[:4] == ["oracle", "oracle_on_off", "oracle_on_off_schedule", "fqi"] and "mpc" in names
    assert data["on_off_bound"]["mip_gap"] == 0.0 and data["on_off_bound"]["replay"]["steps"] > 0
    policies = {p["name"]: p for p in data["policies"]}
    assert policies["fqi"]["reward_mean"] != policies["greedy"]["reward_mean"]  # the model acted, not greedy,
    assert policies["fqi"]["reward_mean"] > 0.5 * policies["random"]["reward_mean"]  # nor at random
    assert (out / "power_day.png").exists() and (out / "soc_ev.png").exists()
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:  # the model's own config and seed: not held out
        main([*args, "--seed", "21"])
    assert exc.value.code == 2
    assert "held-out" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--case", "pv", "--model", str(model), "--out", str(out)])
    assert exc.value.code == 2


def test_on_a_small_fleet_the_part_steps_beat_the_on_off_bound() -> None:
    """The on/off bound is of the whole-step program: with 8 EVs, the part-steps that fill a battery track the small
    reference better than the full steps the program counts, and the replay (and greedy) end above it."""
    ev = evaluate_policies(TINY.with_overrides(seed=1021), Case.load, 2, {}, baselines=("greedy",), record_soc=False)
    loss = ev.on_off_bound["replay"]
    assert loss["replay_reward_short_steps"] > loss["model_reward_short_steps"]  # where they differ, the replay wins
    assert {"oracle_on_off_schedule", "greedy"} <= set(ev.above_on_off_bound)
    assert not ev.bound_violations  # the continuous oracle stays the bound


def _caltech_2020(start: str) -> Config:
    """The bundled 2020 Caltech file replayed from `start` (evaluation seed 1000)."""
    from common.model.bundled import CALTECH_SESSIONS
    from common.model.config import parse_config
    from common.model.sessions import resolve_sessions

    return resolve_sessions(parse_config({"seed": 1000, "fleet": {
        "source": "sessions", "sessions_file": str(CALTECH_SESSIONS), "sessions_start": start}}))


def test_on_a_replay_the_whole_step_program_may_pass_the_continuous_bound_and_is_not_a_violation() -> None:
    """On the bundled Caltech file (stations of 7 kW and less, batteries that fill mid-step) the on/off program counts
    a full step at P where a battery takes less: its own optimum is above the continuous oracle's. That is the
    model's, not a fleet's: the check lists no violation, the paragraph says why, and the replay stays bounded."""
    cfg = _caltech_2020("2020-02-24")
    ev = evaluate_policies(cfg, Case.load, 1, {}, baselines=("greedy",), record_soc=False)
    assert ev.oracle_on_off_gap < 0  # the whole-step optimum above the continuous one
    assert ev.runs["oracle_on_off"].horizon_reward > ev.runs["oracle"].horizon_reward
    assert not ev.bound_violations
    assert ev.runs["oracle_on_off_schedule"].horizon_reward <= ev.runs["oracle"].horizon_reward
    text = format_markdown(ev)
    assert "above the continuous bound: its EVs draw P through the step that fills them" in text
    assert "Bound check (whole horizon, warm-up included): OK" in text


@pytest.mark.parametrize("case", [Case.load, Case.pv])
def test_a_replay_is_evaluated_across_a_daylight_saving_switch_oracles_included(case) -> None:
    """A week of a real site's sessions may hold a switch (2020-03-08 has 23 hours in Los Angeles): the oracles
    solve the calendar's days as the simulator lives them, so `evaluate --sessions` runs there instead of refusing."""
    cfg = _caltech_2020("2020-03-07")
    ev = evaluate_policies(cfg, case, 2, {}, baselines=("greedy",), record_soc=False)
    steps = (23 + 24) * 60 // cfg.time.sim_step_min  # the reported days, March 8 and 9
    for name in ("oracle", "oracle_on_off", "oracle_on_off_schedule", "greedy"):
        assert ev.runs[name].fleet_kw.size == steps, name
    np.testing.assert_array_equal(ev.runs["oracle"].signal_kw, ev.runs["greedy"].signal_kw)  # the same curve or PV
    assert not ev.bound_violations
    assert ev.runs["greedy"].horizon_reward <= ev.runs["oracle"].horizon_reward
