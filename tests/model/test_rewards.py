"""The references and rewards of docs/design.md §5."""

from __future__ import annotations

import numpy as np
import pytest

from common.model.commute import draw_ev_params
from common.model.config import Case, Config
from common.model.rewards import reference_kw, reward


def _energy(kw: np.ndarray, lo_h: float, hi_h: float) -> float:
    hours = np.arange(kw.size) / 6
    return float(kw[(hours >= lo_h) & (hours < hi_h)].sum() / 6)


def test_expected_daily_energy_is_the_mean_round_trip() -> None:
    cfg = Config(seed=9)
    p = draw_ev_params(cfg)
    assert p.expected_daily_kwh == pytest.approx(2 * p.trip_kwh.sum())
    # 100 EVs × 2 × U(1.5, 4.5) kWh → about 600 kWh
    assert 520 < p.expected_daily_kwh < 680


def test_load_reference_blocks() -> None:
    cfg, e = Config(), 600.0
    ref = reference_kw(cfg, Case.load, e)
    assert ref.shape == (144,)
    assert ref.sum() / 6 == pytest.approx(e)
    assert _energy(ref, 0, 6) == pytest.approx(0.40 * e)
    assert _energy(ref, 9, 16) == pytest.approx(0.45 * e)
    assert _energy(ref, 19, 23) == pytest.approx(0.15 * e)
    assert _energy(ref, 6, 9) == 0 and _energy(ref, 16, 19) == 0 and _energy(ref, 23, 24) == 0
    assert ref[0] == pytest.approx(0.40 * e / 6)  # kW level of the night block


def test_ramp_reference_drops_to_a_tenth() -> None:
    cfg, e = Config(), 612.0
    ref = reference_kw(cfg, Case.ramp, e)
    assert ref.sum() / 6 == pytest.approx(e)
    level = e / (20 + 0.1 * 4)
    hours = np.arange(144) / 6
    drop = (hours >= 17) & (hours < 21)
    np.testing.assert_allclose(ref[~drop], level)
    np.testing.assert_allclose(ref[drop], 0.1 * level)


def test_block_edges_off_the_grid_are_step_means() -> None:
    data = Config().model_dump(mode="json")
    data["load"]["blocks"] = [dict(start_h=0.05, end_h=1.0, share=1.0)]  # starts at 00:03
    cfg = Config.model_validate(data)
    ref = reference_kw(cfg, Case.load, 57.0)
    level = 57.0 / 0.95
    assert ref[0] == pytest.approx(level * 0.7)
    assert ref.sum() / 6 == pytest.approx(57.0)


def test_rewards() -> None:
    assert reward(Case.load, 30.0, 40.0) == pytest.approx(-100.0)
    assert reward(Case.ramp, 45.0, 40.0) == pytest.approx(-25.0)
    assert reward(Case.pv, 30.0, 40.0) == pytest.approx(30.0)
    assert reward(Case.pv, 50.0, 40.0) == pytest.approx(40.0)
    np.testing.assert_allclose(reward(Case.load, np.array([0, 5, 10.0]), 5.0), [-25, 0, -25])
    with pytest.raises(ValueError):
        reference_kw(Config(), Case.pv, 1.0)
