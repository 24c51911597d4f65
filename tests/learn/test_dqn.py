"""The DQN baseline: the optional extra, acting inside H_t, determinism, and safe loading."""

from __future__ import annotations

import builtins
import json

import numpy as np
import pytest

from common.learn import dqn
from common.learn.dqn import DQNEnv, DQNModelError, DQNSettings, DRLUnavailableError, load_dqn, require_drl, train_dqn
from common.model.config import Case, Config
from common.sim.env import EVFleetEnv
from common.sim.simulator import simulate

TINY = Config(seed=4).with_fleet_size(8)
FAST = DQNSettings(net_arch=(16, 16), gradient_steps_per_day=10, batch_size=32, buffer_size=1000)

needs_drl = pytest.mark.skipif(not dqn.available(), reason="torch / stable-baselines3 not installed (extra drl)")


def test_missing_extra_names_it(monkeypatch) -> None:
    real_import = builtins.__import__

    def no_torch(name, *args, **kwargs):
        if name.split(".")[0] in ("torch", "stable_baselines3"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_torch)
    with pytest.raises(DRLUnavailableError, match=r"extra `drl`"):
        require_drl()
    with pytest.raises(DRLUnavailableError, match="drl"):
        train_dqn(TINY, Case.load, 1, FAST)


def test_wrapper_normalises_and_explores_inside_the_feasible_set() -> None:
    env = DQNEnv(EVFleetEnv(TINY, Case.pv, days=1))
    obs, info = env.reset(seed=4)
    env.action_space.seed(0)
    lows, highs = [], []
    for _ in range(72):
        lo, hi = info.get("next_n_min", info.get("n_min")), info.get("next_n_max", info.get("n_max"))
        draws = [int(env.action_space.sample()) for _ in range(20)]
        assert all(lo <= a <= hi for a in draws)
        lows.append(lo)
        highs.append(hi)
        obs, r, _, trunc, info = env.step(draws[0])
        assert obs.dtype == np.float32
        assert 0.0 <= obs[0] < 1.0 and 0.0 <= obs[1] <= obs[2] <= 1.0  # t/1440, n/N
        assert obs[-1] in (pytest.approx(1 / 3), pytest.approx(2 / 3), pytest.approx(1.0))  # I2/3
        assert r == pytest.approx(info["raw_reward"] / (8 * 5.0))
    assert trunc and max(highs) > min(lows)


@needs_drl
def test_dqn_trains_acts_within_h_and_is_deterministic(tmp_path) -> None:
    days = []
    res = train_dqn(TINY, Case.load, 2, FAST, snapshot_days=(0, 1), on_day=days.append)
    assert [d.day for d in days] == [0, 1] and res.log == days
    assert days[0].epsilon == 1.0 and days[1].epsilon == pytest.approx(0.975)
    assert sorted(res.snapshots) == [0, 1] and res.model.trained_days == 2
    again = train_dqn(TINY, Case.load, 2, FAST, snapshot_days=(0,))
    state = np.array([600.0, 1, 5, 400, 0.6, 0.1, 0.2, 0.3])
    np.testing.assert_array_equal(res.model.q_values(state), again.model.q_values(state))
    assert not np.array_equal(res.snapshots[0].q_values(state), res.model.q_values(state))  # it learned on day 1

    result = simulate(TINY.with_overrides(seed=99), res.model.policy(), 2, Case.load)
    t = result.trace
    assert np.all((t["action"] >= t["n_min"]) & (t["action"] <= t["n_max"]))
    assert sum(d.deadline_misses for d in result.days) == 0

    zpath = res.model.save(tmp_path / "m")
    meta = json.loads((tmp_path / "m" / "dqn.json").read_text())
    assert meta["case"] == "load" and meta["n_actions"] == 9 and meta["trained_days"] == 2
    loaded = load_dqn(tmp_path / "m", TINY, Case.load)
    np.testing.assert_allclose(loaded.q_values(state), res.model.q_values(state), rtol=1e-6)
    with pytest.raises(DQNModelError, match="ramp"):
        load_dqn(zpath, TINY, Case.ramp)
    with pytest.raises(DQNModelError, match="actions"):
        load_dqn(zpath, TINY.with_fleet_size(9), Case.load)
    blob = bytearray(zpath.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    zpath.write_bytes(bytes(blob))
    with pytest.raises(DQNModelError, match="hash"):
        load_dqn(zpath, TINY, Case.load)
    with pytest.raises(DQNModelError, match=r"dqn\.json"):
        load_dqn(tmp_path / "nowhere" / "dqn.zip", TINY)


TRIPPED: list[str] = []


def _tripwire() -> dict:
    """What a planted pickle calls when unpickled: arbitrary code from a model file."""
    TRIPPED.append("unpickled")
    return {}


class _Planted:
    def __reduce__(self):
        return (_tripwire, ())


@needs_drl
def test_loading_never_unpickles(tmp_path, monkeypatch) -> None:
    """`load_dqn` reads only the weights (torch weights-only), never SB3's cloudpickled data."""
    import cloudpickle

    res = train_dqn(TINY, Case.load, 1, FAST)
    res.model.save(tmp_path)

    def boom(*_a, **_k):
        raise AssertionError("unpickled")

    monkeypatch.setattr(cloudpickle, "loads", boom)
    monkeypatch.setattr("pickle.loads", boom)
    load_dqn(tmp_path, TINY, Case.load)


@needs_drl
def test_planted_code_in_the_weights_is_refused_not_run(tmp_path) -> None:
    """A policy.pth whose pickle calls a function (its hash rewritten to match): a full unpickler would run it;
    the weights-only one refuses the file, with one line."""
    import hashlib
    import io
    import zipfile

    import torch

    train_dqn(TINY, Case.load, 1, FAST).model.save(tmp_path)
    zpath = tmp_path / "dqn.zip"
    planted = io.BytesIO()
    torch.save({"q_net.q_net.0.weight": _Planted()}, planted)
    out = io.BytesIO()
    with zipfile.ZipFile(zpath) as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            dst.writestr(item, planted.getvalue() if item.filename == "policy.pth" else src.read(item))
    zpath.write_bytes(out.getvalue())
    meta = json.loads((tmp_path / "dqn.json").read_text())
    meta["zip_sha256"] = hashlib.sha256(out.getvalue()).hexdigest()
    (tmp_path / "dqn.json").write_text(json.dumps(meta))
    TRIPPED.clear()
    with pytest.raises(DQNModelError, match="cannot read the network weights") as exc:
        load_dqn(tmp_path, TINY, Case.load)
    assert TRIPPED == [] and "\n" not in str(exc.value)
