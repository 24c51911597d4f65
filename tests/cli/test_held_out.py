"""`evaluate` refuses the training seed (issue 24): the seed draws the EVs and their trips whatever the fleet size,
so another `--evs` on the same seed runs on the drivers the model trained on."""

from __future__ import annotations

import pytest


class _StartedError(Exception):
    pass


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from services.cli import main

    out = tmp_path_factory.mktemp("train")
    with pytest.raises(SystemExit) as exc:
        main(["train", "--case", "load", "--days", "1", "--evs", "8", "--trees", "2", "--iterations", "2",
              "--seed", "3", "--out", str(out)])
    assert exc.value.code in (0, None)
    return out / "model.npz"


@pytest.fixture
def started(monkeypatch):
    def tripwire(*_a, **_k):
        raise _StartedError

    monkeypatch.setattr("common.yardstick.run.evaluate_policies", tripwire)


def test_the_training_seed_at_another_fleet_size_is_refused(model, tmp_path, cli, started) -> None:
    r = cli("evaluate", "--case", "load", "--model", model, "--seed", "3", "--evs", "12", "--days", "1",
            "--out", tmp_path / "ev")
    assert r.code == 2
    assert len(r.err_lines) == 1, r.err
    assert r.err_lines[0].startswith("evfleet: error: --seed: evaluation seed 3 equals the model's training seed")
    assert not (tmp_path / "ev" / "results.json").exists()


@pytest.mark.parametrize("seed", [None, "4"])
def test_another_seed_runs(model, tmp_path, cli, started, seed) -> None:
    args = ["evaluate", "--case", "load", "--model", model, "--evs", "12", "--days", "1", "--out", tmp_path / "ev"]
    with pytest.raises(_StartedError):  # it gets as far as the evaluation
        cli(*args, *(["--seed", seed] if seed else []))
