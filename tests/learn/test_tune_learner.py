"""benchmarks/tune_learner.py: each variant moves the one default it names, paired against the real defaults."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from common.learn.fqi import FittedQIteration
from common.learn.training import evaluate, train
from common.model.config import Case, Config

ROOT = Path(__file__).resolve().parents[2]


def test_a_tiny_tuning_run_pairs_each_variant_with_the_defaults(tmp_path) -> None:
    out = tmp_path / "tune"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "tune_learner.py"), "--cases", "pv", "--seeds", "100", "--days",
           "3", "--eval-days", "1", "--variants", "margin_0", "leaf_10", "--out", str(out)]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True, timeout=300)
    data = json.loads((out / "tune_learner.json").read_text())
    assert data["defaults"] == {"min_samples_leaf": 5, "max_features": 0.5, "regrow_days": 2, "explore_width": 2,
                                "deviation_margin": None}
    runs = {r["variant"]: r for r in data["rows"]}
    assert set(runs) == {"default", "margin_0", "leaf_10", "greedy"}
    assert runs["margin_0"]["params"] == {"deviation_margin": 0.0} and runs["default"]["params"] == {}
    # the defaults' row is FittedQIteration() itself on the same seed and days
    direct = train(Config(seed=100), Case.pv, 3, FittedQIteration(random_state=100)).model
    held = evaluate(Config(seed=1100), Case.pv, direct, 1)
    assert runs["default"]["held_out_pv_utilisation"] == held[0].pv_utilisation
    assert runs["margin_0"]["held_out_pv_utilisation"] != runs["default"]["held_out_pv_utilisation"]
    summary = {s["variant"]: s for s in data["summary"]}
    d = summary["margin_0"]["minus_full"]["100"]
    assert d == pytest.approx(100 * (runs["margin_0"]["held_out_pv_utilisation"]
                                      - runs["default"]["held_out_pv_utilisation"]))
    assert "margin_0" in (out / "tune_learner.md").read_text() and "Δ default" in (out / "tune_learner.md").read_text()


def test_report_seeds_are_refused() -> None:
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "tune_learner.py"), "--seeds", "0", "100"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "report seeds" in r.stderr


@pytest.mark.parametrize("text, says", [("{bad", "is not JSON"), ("[1]", "not a JSON object"),
                                        ('{"nope": 1}', "no parameter 'nope'")])
def test_learner_parameters_from_json_say_what_is_wrong(text: str, says: str) -> None:
    from common.learn.fqi import learner_params

    with pytest.raises(ValueError, match=says):
        learner_params(text)
    assert learner_params('{"gamma": 0.9, "features": ["t"], "random_state": 3}') == {"gamma": 0.9,
                                                                                      "features": ("t",)}


@pytest.mark.parametrize("script, option", [("tune_drivers.py", "--learner"), ("bench_train.py", "--params"),
                                            ("bench_features.py", "--params")])
def test_a_benchmark_given_bad_learner_json_exits_with_one_line(script: str, option: str) -> None:
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), option, "{bad"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "is not JSON" in r.stderr.strip().splitlines()[-1]  # argparse's usage may come before the one line
