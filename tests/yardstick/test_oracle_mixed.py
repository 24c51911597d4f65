"""The oracle on a mixed fleet (docs/design.md §7.1, §9.3): each EV's own max power, modulating stations treated
continuously and on/off ones as on/off; the paper's fleet keeps its network LP."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.model.config import Case
from common.yardstick.oracle import solve_oracle
from tests.yardstick.test_oracle import CFG, Q, tiny


def _mixed(h, max_kw, modulating):
    return dataclasses.replace(h, ev_max_kw=np.asarray(max_kw, float), ev_modulating=np.asarray(modulating, bool))


def test_a_modulating_station_lands_between_on_off_levels():
    """One EV, one step, 3 kW bought: on/off at 5 kW misses by 2 kW (4 kW²), or draws nothing (9 kW²); a
    modulating station draws exactly 3."""
    h = tiny(Case.load, [3.0], [0.0], [(0, 0, 1, 0.0, 0.0, True)])
    on_off = solve_oracle(CFG, Case.load, 1, on_off=True, horizon=h)
    assert on_off.reward == pytest.approx(-4.0)
    mod = solve_oracle(CFG, Case.load, 1, on_off=True, horizon=_mixed(h, [5.0], [True]))
    assert mod.reward == pytest.approx(0.0, abs=1e-6) and mod.fleet_kw[0] == pytest.approx(3.0)


def test_stations_of_different_powers_are_counted_in_kw_not_in_evs():
    """A 5 kW and a 2 kW on/off station, 5 then 2 kW bought, each EV needing one step: the oracle charges the
    5 kW one first and the 2 kW one second — one EV each step, which a count cannot tell apart."""
    h = tiny(Case.load, [5.0, 2.0], [0.0, 0.0], [(0, 0, 2, Q, 0.0, True), (1, 0, 2, 2.0 / 6.0, 0.0, True)])
    sol = solve_oracle(CFG, Case.load, 1, on_off=True, horizon=_mixed(h, [5.0, 2.0], [False, False]))
    assert sol.status == "optimal" and sol.reward == pytest.approx(0.0, abs=1e-9)
    assert sol.fleet_kw.tolist() == pytest.approx([5.0, 2.0]) and sol.max_fractionality < 1e-6
    bound = solve_oracle(CFG, Case.load, 1, horizon=_mixed(h, [5.0, 2.0], [False, False]))
    assert bound.reward >= sol.reward - 1e-6  # the continuous program bounds it


def test_pv_on_a_mixed_fleet_is_used_up_to_the_pv():
    h = tiny(Case.pv, [4.0, 4.0], [0.0, 0.0], [(0, 0, 2, 0.0, 0.0, True), (1, 0, 2, 0.0, 0.0, True)])
    on_off = solve_oracle(CFG, Case.pv, 1, on_off=True, horizon=_mixed(h, [5.0, 3.0], [False, False]))
    assert on_off.reward == pytest.approx(8.0)  # 5 kW clipped at the 4 kW of PV, both steps
    mod = solve_oracle(CFG, Case.pv, 1, on_off=True, horizon=_mixed(h, [5.0, 3.0], [True, True]))
    assert mod.reward == pytest.approx(8.0) and mod.fleet_kw.max() <= 8.0 + 1e-9
