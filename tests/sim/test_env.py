"""The Gymnasium environment: API conformance, seeding, clipping into H_t, episode length."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from common.control.state import feature_names
from common.model.config import Case, Config
from common.sim.env import EVFleetEnv
from common.sim.simulator import FleetSim

SMALL = Config(seed=3).with_fleet_size(20)


@pytest.mark.parametrize("case", [Case.load, Case.pv])
def test_check_env_passes(case) -> None:
    env = EVFleetEnv(SMALL, case, days=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # only advisory: I1 has no finite upper bound, no render spec
        check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (10 if case is Case.pv else 8,)
    assert env.action_space.n == 21


def test_seeded_resets_reproduce_and_seed_is_the_config_seed() -> None:
    env = EVFleetEnv(SMALL, Case.ramp, days=1)

    def run(seed):
        obs, info = env.reset(seed=seed)
        out = [obs]
        for a in (0, 5, 20, 3, 11):
            obs, r, *_ = env.step(a)
            out += [obs, np.array([r])]
        return np.concatenate(out), info

    a, info_a = run(11)
    assert info_a["seed"] == 11 and env.run_config.seed == 11
    b, _ = run(11)
    c, _ = run(12)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    first = FleetSim(SMALL.with_overrides(seed=11), Case.ramp).reset()
    np.testing.assert_array_equal(run(11)[0][:8], first.select(feature_names(Case.ramp)))


def test_unseeded_resets_are_reproducible_after_a_seeded_one() -> None:
    env = EVFleetEnv(SMALL, Case.load, days=1)
    env.reset(seed=4)
    s1 = env.reset()[1]["seed"]
    env.reset(seed=4)
    s2 = env.reset()[1]["seed"]
    assert s1 == s2
    fresh = EVFleetEnv(SMALL, Case.load, days=1)
    assert fresh.reset()[1]["seed"] == SMALL.seed


def test_actions_outside_h_are_clipped_and_reported() -> None:
    env = EVFleetEnv(SMALL, Case.load, days=1)
    _, info = env.reset(seed=1)
    seen_low = seen_high = False
    for k in range(72):
        n_min, n_max = info.get("next_n_min", info["n_min"]), info.get("next_n_max", info["n_max"])
        want = 0 if k < 36 else 20  # too few until noon (EVs become critical), then too many
        _, _, _, truncated, info = env.step(want)
        assert info["n_min"] == n_min and info["n_max"] == n_max and info["requested"] == want
        assert n_min <= info["action"] <= n_max
        assert info["action"] == min(max(want, n_min), n_max)
        assert info["clipped"] == (info["action"] != want)
        seen_low |= want < n_min
        seen_high |= want > n_max
        if truncated:
            break
    assert seen_high and seen_low


def test_a_day_is_72_steps_and_ends_truncated() -> None:
    env = EVFleetEnv(SMALL, Case.pv, days=1)
    obs, _ = env.reset(seed=2)
    assert obs in env.observation_space
    total, steps, summary = 0.0, 0, None
    while True:
        obs, r, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs in env.observation_space and not terminated
        total += r
        steps += 1
        summary = info.get("day_summary", summary)
        if truncated:
            break
    assert steps == 72
    assert summary is not None and summary["reward"] == pytest.approx(total)
    with pytest.raises(RuntimeError):
        env.step(0)


def test_two_day_episode() -> None:
    env = EVFleetEnv(SMALL, Case.load, days=2)
    env.reset(seed=0)
    flags = [env.step(0)[3] for _ in range(144)]
    assert flags[-1] and not any(flags[:-1])


def test_the_action_mask_is_the_feasible_set_of_the_state_returned() -> None:
    env = EVFleetEnv(SMALL, Case.load, days=1)
    _, info = env.reset(seed=5)
    masks_differ = False
    for _ in range(72):
        mask = info["action_mask"]
        n_min, n_max = info.get("next_n_min", info["n_min"]), info.get("next_n_max", info["n_max"])
        assert mask.dtype == np.int8 and mask.shape == (env.action_space.n,)
        np.testing.assert_array_equal(np.flatnonzero(mask), np.arange(n_min, n_max + 1))
        np.testing.assert_array_equal(env.action_masks(), mask)
        # an action the mask allows is applied as asked, never clipped
        want = int(np.flatnonzero(mask)[-1])
        _, _, _, truncated, info = env.step(want)
        assert info["action"] == want and not info["clipped"]
        masks_differ |= not np.array_equal(info["action_mask"], mask)
        if truncated:
            break
    assert masks_differ  # H_t moves through the day: a constant mask would pass the rest by luck
