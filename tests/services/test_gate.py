"""The gate (common/yardstick/gate.py), the replay of recorded signals, the night's work (nightly.py) and an
operator's `evfleet model list|promote|rollback` on its results."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.control.registry import make_policy
from common.learn.drivers import DriverModel, fit_site_model
from common.learn.fqi import FittedQIteration
from common.model.config import Case
from common.model.recorded import RecordedSignals
from common.model.sessions import build_replay
from common.yardstick.gate import Contender, judge, verdict
from common.yardstick.run import run_policy
from services.aggregator.nightly import run_night
from services.cli import main
from tests.services.site_harness import run_site, sessions_config
from tests.services.test_site_history import LEARNER, Nights


def test_the_rule_beats_incumbent_and_greedy_paired_per_day_with_no_controller_miss():
    base = {"incumbent": np.array([-10.0, -10.0, -10.0]), "greedy": np.array([-12.0, -9.0, -11.0])}
    ok = {"candidate": 0, "incumbent": 0, "greedy": 0}
    v = verdict(Case.load, {"candidate": np.array([-8.0, -11.0, -9.0]), **base}, ok, "m4", "m3")
    assert v.promoted and v.figures["vs_incumbent"] == 2.0 and v.figures["vs_greedy"] == 4.0  # worse on a day: paired
    assert [d["vs_greedy"] for d in v.figures["per_day"]] == [4.0, -2.0, 2.0]
    v = verdict(Case.load, {**base, "candidate": base["greedy"].copy(), "incumbent": np.full(3, -13.0)}, ok, "m4",
                "m3")
    assert not v.promoted and "+0 kW² a day against greedy" in v.reason  # a tie is no win
    v = verdict(Case.load, {"candidate": np.array([-1.0, -1.0, -1.0]), **base}, {**ok, "candidate": 1}, "m4", "m3")
    assert not v.promoted and "1 controller miss" in v.reason
    v = verdict(Case.load, {"candidate": np.array([-11.0, -10.0, -10.0]), **base}, ok, "m4", "m3")
    assert not v.promoted and v.reason.startswith("refused: -0.333 kW² a day against m3")
    assert v.figures["days_better"] == {"incumbent": 0, "greedy": 2}
    pv = {"candidate": np.array([0.8, np.nan]), "incumbent": np.array([0.7, np.nan]), "greedy": np.array([0.75, 0.1])}
    v = verdict(Case.pv, pv, ok, "m2", None)  # a day without a PV figure counts 0 for everyone
    assert not v.promoted and "greedy" in v.reason and "percentage points" in v.reason


def test_a_replay_follows_the_recorded_curve_and_is_judged_against_it():
    cfg = sessions_config()
    n = cfg.time.calendar().day_start_step(2)
    sig = RecordedSignals(cfg, np.full(n, 3.0), np.full(n, np.nan), np.zeros(2, int), np.zeros(2, int))
    run = run_policy(cfg, Case.load, make_policy("greedy"), 2, warmup_days=0, signals=sig, record_soc=False)
    assert np.all(run.signal_kw == 3.0)
    assert run.reward.sum() == pytest.approx(-np.sum((3.0 - run.fleet_kw) ** 2))
    sim = run_policy(cfg, Case.load, make_policy("greedy"), 2, warmup_days=0, record_soc=False)
    assert not np.allclose(sim.signal_kw, 3.0)  # without them: the simulated site's curve


def test_judge_replays_the_days_and_refuses_what_does_not_beat_greedy():
    cfg = sessions_config()
    v = judge(cfg, Case.load, 2, None, Contender("uncontrolled", make_policy("uncontrolled")), None)
    ref = run_policy(cfg, Case.load, make_policy("uncontrolled"), 2, warmup_days=0, record_soc=False)
    greedy = run_policy(cfg, Case.load, make_policy("greedy"), 2, warmup_days=0, record_soc=False)
    assert not v.promoted and v.figures["days_better"]["greedy"] == 0
    assert [d["candidate"] for d in v.figures["per_day"]] == ref.reward.tolist()
    assert v.figures["vs_greedy"] == pytest.approx(float((ref.reward - greedy.reward).sum()))
    assert v.figures["dates"] == ["2020-02-04", "2020-02-05"]
    tie = judge(cfg, Case.load, 2, None, Contender("greedy too", make_policy("greedy")), None)
    assert not tie.promoted and tie.figures["vs_greedy"] == 0.0


def _cli(capsys, *args: str) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    cap = capsys.readouterr()
    return int(exc.value.code or 0), cap.out + cap.err


def test_a_night_refits_q_and_the_driver_model_gates_and_writes_down_and_an_operator_steps_back(tmp_path, capsys):
    cfg = sessions_config("2020-02-11")
    drivers = fit_site_model(cfg, build_replay(cfg).history, 0.0, ("stay_h",))
    assert drivers is not None
    site = Nights(tmp_path / "site.sqlite", "t", cfg, Case.load,
                  FittedQIteration(**LEARNER, driver_features=True), explore=0.1, drivers=drivers, log=lambda m: None)
    run_site(cfg, Case.load, 2, site, site.policy)
    site.close()
    db = tmp_path / "site.sqlite"
    m1, v1 = run_night(db, 1, gate_days=2, log=lambda m: None)
    m2, v2 = run_night(db, 1, gate_days=2, bad=True, log=lambda m: None)
    assert (m1, m2) == (1, 2)
    code, text = _cli(capsys, "model", "list", db, "--json")
    assert code == 0, text
    listed = json.loads(text)
    models = {m["model"]: m for m in listed["models"]}
    assert models["m2"]["note"] == "the wrong objective (a drill)" and models["m2"]["promoted"] is False
    for m, v in (("m1", v1), ("m2", v2)):
        f = models[m]["figures"]
        assert models[m]["reason"] == v.reason and f["days"] == 2 and len(f["per_day"]) == 2
        assert f["controller_misses"]["candidate"] == 0 and f["incumbent"].startswith(("greedy", "m1"))
        assert (tmp_path / "site-models" / f"{m}-drivers.npz").is_file()  # refitted with the Q, replayed with it
    assert DriverModel.load(tmp_path / "site-models" / "m1-drivers.npz").levels == drivers.levels
    # The replay of the night is the gate's own: the candidate with its refitted driver model, greedy without.
    assert models["m1"]["figures"]["total"]["greedy"] == pytest.approx(sum(
        d["greedy"] for d in models["m1"]["figures"]["per_day"]))
    before = listed["driving"]
    assert before == ("m1" if v1.promoted else "greedy")
    code, text = _cli(capsys, "model", "promote", db, "m2")  # an operator overrides the gate
    assert code == 0 and "m2 drives" in text
    again = Nights(db, "t", cfg, Case.load, FittedQIteration(**LEARNER, driver_features=True), drivers=drivers,
                   log=lambda m: None)
    _, core = run_site(cfg, Case.load, 2, again, again.policy, steps=2)
    assert again.policy.model == 2 and core.policy.name == "fqi m2" and core.learning["model"].startswith("m2")
    assert core.control.beliefs is not None  # ... planning with m2's driver model
    again.close()
    code, text = _cli(capsys, "model", "rollback", db)
    assert code == 0 and f"{before} drives again (was m2)" in text
    code, text = _cli(capsys, "model", "list", db, "--json")
    assert json.loads(text)["driving"] == before
    assert _cli(capsys, "model", "promote", db, "m9")[0] == 2
    code, text = _cli(capsys, "history", "export", db, "--format", "acn-json", "--out", tmp_path / "h.json")
    assert code == 0 and "stays of site t" in text and (tmp_path / "h.json").is_file()
    assert _cli(capsys, "history", "export", tmp_path / "none.sqlite")[0] == 2
