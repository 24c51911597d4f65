"""Stations that do not do as told (a gateway's closed loop, docs/ocpp.md): a non-follower is a fixed load inside the
band and under the site limit, a non-drawing EV leaves H_t, the other EVs make up the power — all in common/control,
so the simulator, the aggregator and every policy see the same."""

from __future__ import annotations

import numpy as np
import pytest

from common.control.controller import Controller
from common.control.dispatch import band_kw, commanded_kw, predicted_fleet_kw
from common.control.mpc import MPC
from common.control.state import fleet_sets
from common.model.config import Case, Config, parse_config
from common.model.station_report import Report

NOW = 600
FLAT = np.full(2, 16.0)  # the reference over the control step: 16 kW


def controller(rows: list[dict], config: Config | None = None, **flags: list[bool]) -> Controller:
    """Three modulating 11 kW EVs (6 A minimum), laxity in row order; `flags` as a gateway reports them."""
    n = len(rows)
    ctl = Controller(config or Config(), Case.load, n)
    col = lambda k, d: np.array([r.get(k, d) for r in rows], dtype=float)  # noqa: E731
    ctl.view.apply(Report(np.ones(n, bool), col("departure", NOW + 600), col("needed", 5.0), col("to_full", 30.0),
                          np.full(n, 11.0), np.full(n, np.nan), np.full(n, 4.1), np.ones(n, bool),
                          power_kw=col("power", 0.0),
                          not_following=np.array(flags["nf"]) if "nf" in flags else None,
                          not_drawing=np.array(flags["nd"]) if "nd" in flags else None))
    ctl.view.target_kw = 16.0
    return ctl


ROWS = [{"departure": NOW + 500}, {"departure": NOW + 550}, {"departure": NOW + 600, "power": 11.0}]


def greedy(ctl: Controller) -> tuple[int, np.ndarray]:
    """Greedy's choice against 16 kW and what it commands (what `Decision.greedy_action` does)."""
    sets = fleet_sets(ctl.view, NOW, ctl.config)
    kw = predicted_fleet_kw(sets, ctl.view, 2, 10, 16.0)[sets.n_min:sets.n_max + 1]
    a = sets.n_min + int(np.argmin(((kw - FLAT) ** 2).sum(axis=1)))
    return a, commanded_kw(sets, ctl.view, a, 16.0)


def test_a_non_follower_is_a_fixed_load_and_the_others_make_up_the_rest():
    ctl = controller(ROWS)
    a, kw = greedy(ctl)
    assert (a, kw.tolist()) == (2, [11.0, 5.0, 0.0])  # everyone follows: 11 + 5 = 16 kW
    # The third station draws 11 kW under its 0 kW limit: its power is fixed, the other two share the 5 kW left.
    ctl = controller(ROWS, nf=[False, False, True])
    sets = fleet_sets(ctl.view, NOW, ctl.config)
    assert sets.can_charge.tolist() == [True, True, False] and sets.fixed_kw == 11.0
    assert band_kw(sets, ctl.view) == (11.0, 33.0)  # the band sits on the fixed load
    a, kw = greedy(ctl)
    assert (a, kw.tolist()) == (1, [5.0, 0.0, 0.0])
    assert kw.sum() + sets.fixed_kw == 16.0  # the fleet still draws what was bought
    assert predicted_fleet_kw(sets, ctl.view, 2, 10, 16.0)[0].tolist() == [11.0, 11.0]  # a = 0: the fixed load


def test_under_the_site_limit_the_fixed_load_comes_off_first():
    ctl = controller(ROWS, parse_config({"site": {"max_kw": 20.0}}), nf=[False, False, True])
    sets = fleet_sets(ctl.view, NOW, ctl.config)
    assert sets.free_kw == 9.0 and sets.n_max == 1  # 11 kW do not fit the 9 kW left; 4.1 does
    assert commanded_kw(sets, ctl.view, 1, 30.0).tolist() == [9.0, 0.0, 0.0]
    assert band_kw(sets, ctl.view) == (11.0, 20.0)


def test_a_non_drawing_ev_leaves_h_and_the_others_take_its_share():
    ctl = controller([*ROWS[:2], {"departure": NOW + 40, "needed": 8.0}], nd=[True, False, False])
    sets = fleet_sets(ctl.view, NOW, ctl.config)
    assert sets.can_charge.tolist() == [False, True, True] and sets.n_max == 2 and sets.fixed_kw == 0.0
    _, kw = greedy(ctl)
    assert kw[0] == 0.0 and kw.sum() == 16.0  # the first EV gets nothing; the others draw the 16 kW
    # A report without the flags (the station follows again) puts it back.
    ctl.view.apply(Report(np.ones(1, bool), np.array([NOW + 500.0]), np.array([5.0]), np.array([30.0]),
                          np.array([11.0]), np.array([np.nan])), np.array([0]))
    assert fleet_sets(ctl.view, NOW, ctl.config).can_charge.tolist() == [True, True, True]


def test_mpc_plans_around_the_fixed_load():
    from common.control.policy import Decision

    ctl = controller(ROWS, nf=[False, False, True])
    sets = fleet_sets(ctl.view, NOW, ctl.config)
    d = Decision(Case.load, 0, NOW, np.zeros(len(ctl.features)), ctl.features, sets, ctl.view, FLAT, 10,
                 np.full(144, 16.0), 144)
    mpc = MPC()
    mpc.reset(Config(), Case.load)
    assert mpc.plan(d) == pytest.approx(FLAT, abs=1e-6)  # the program's power includes the 11 kW it cannot move
    assert mpc.act(d) == 1


def test_without_flags_nothing_changes():
    ctl = controller(ROWS)
    sets = fleet_sets(ctl.view, NOW, ctl.config)
    assert sets.fixed_kw == 0.0 and not ctl.view.not_following.any() and not ctl.view.not_drawing.any()
