"""Planning with the departures a driver model believes (docs/design.md §9.7): earlier than declared, never later;
early leavers served, the declared promise kept."""

from __future__ import annotations

import numpy as np
import pytest

from common.control.beliefs import DRIVER_FEATURES, DepartureBeliefs, arriving_kwh
from common.control.controller import Controller
from common.control.observation import FleetView
from common.learn.drivers import fit_site_model
from common.model.config import Case, parse_config
from common.model.sessions import build_replay
from common.model.station_report import Report
from tests.drivers_data import greedy_week, habits_config


class Fixed:
    """A driver model that believes every stay lasts `hours` at its quantiles (a spread around it)."""

    levels = (0.1, 0.5, 0.9)

    def __init__(self, hours: float, spread: float = 0.5) -> None:
        self.hours, self.spread = hours, spread

    def stay_quantiles(self, facts):
        h = np.array([self.hours - self.spread, self.hours, self.hours + self.spread])
        return np.tile(h, (facts.n, 1))

    def arrivals_kwh(self):
        out = np.zeros((2, 24))
        out[0, 8] = 30.0
        return out


def _view(n: int, now: float, declared_h: float, need: float = 10.0) -> FleetView:
    view = FleetView(n)
    one = np.ones(n)
    view.apply(Report(np.ones(n, bool), one * (now + 60 * declared_h), one * need, one * need, one * 5.0, one * np.nan,
                      station_id=[f"S{i}" for i in range(n)]), at_min=now)
    return view


def test_planned_departures_lie_between_now_and_the_declared_one_and_move_on_with_the_stay():
    cfg = parse_config({})
    cal = cfg.time.calendar()
    b = DepartureBeliefs(Fixed(3.0), 0.5, cal, 2)
    view = _view(2, 480, declared_h=8.0)
    b.refresh(view)
    idx, planned = b.planned(view, 480)
    assert idx.tolist() == [0, 1] and np.allclose(planned, 480 + 180)  # the median: 3 h, not the declared 8 h
    _, late = b.planned(view, 480 + 200)  # past the belief, still plugged: later than now, never past 8 h
    assert np.all(late > 480 + 200) and np.all(late <= 480 + 480)
    _, lower = b.planned(view, 480, quantile=0.1)
    assert np.all(lower < planned)
    short = _view(1, 480, declared_h=1.0)  # declared sooner than believed: the declaration bounds the belief
    b2 = DepartureBeliefs(Fixed(3.0), 0.5, cal, 1)
    b2.refresh(short)
    assert b2.planned(short, 480)[1][0] == pytest.approx(480 + 60)
    untimed = FleetView(1)  # a report without a time: the stay's start is unknown, so no belief
    untimed.apply(Report(np.ones(1, bool), np.full(1, 900.0), np.ones(1), np.ones(1), np.full(1, 5.0), np.ones(1)))
    b3 = DepartureBeliefs(Fixed(3.0), 0.5, cal, 1)
    b3.refresh(untimed)
    assert b3.planned(untimed, 480)[0].size == 0


def test_leaving_and_arriving_energies_are_the_learners_inputs():
    cfg = parse_config({})
    cal = cfg.time.calendar()
    b = DepartureBeliefs(Fixed(0.5, spread=0.1), 0.5, cal, 3)
    view = _view(3, 420, declared_h=8.0, need=4.0)
    b.refresh(view)
    feats = dict(zip(DRIVER_FEATURES, b.features(view, 420), strict=True))
    # Believed 0.4 / 0.5 / 0.6 h at 10 / 50 / 90 %; beyond the top level the belief spreads up to the declared 8 h.
    assert feats["leaving_1h_kwh"] == pytest.approx(12.0 * (0.9 + 0.1 * (1.0 - 0.6) / (8.0 - 0.6)))
    assert feats["arriving_2h_kwh"] == pytest.approx(30.0) and feats["arriving_rest_kwh"] == pytest.approx(30.0)
    assert arriving_kwh(Fixed(1).arrivals_kwh(), False, 8.5, 9.0) == pytest.approx(15.0)
    control = Controller(cfg, Case.load, 3, beliefs=b)
    control.view = view
    d = control.decide(420)
    assert d.features[-len(DRIVER_FEATURES):] == DRIVER_FEATURES and d.state.size == len(d.features)
    # What the MPC plans for: the same profile per simulation step until midnight (30 kWh between 8:00 and 9:00).
    step = cfg.time.sim_step_min
    assert d.arrivals_kwh is not None and d.arrivals_kwh.size == d.steps_to_midnight
    at = (480 - 420) // step
    np.testing.assert_allclose(d.arrivals_kwh[at : at + 60 // step], 30.0 * step / 60)
    assert d.arrivals_kwh.sum() == pytest.approx(30.0)
    assert control.decide(8 * 60 + 30).arrivals_kwh.sum() == pytest.approx(15.0)
    assert Controller(cfg, Case.load, 3).features[-1] not in DRIVER_FEATURES


@pytest.mark.parametrize("profile, kept", [("stay", 0.5), ("at_once", 0.6)])
def test_early_leavers_are_served_and_nobody_who_stays_is_left_short(tmp_path, profile, kept):
    # On the curve bought as charged at once, greedy on declared departures already gives early leavers more.
    cfg = habits_config(tmp_path, start="2020-05-18", drivers={"max_iter": 30, "quantile": 0.3},
                        fleet={"sessions_profile": profile})
    model = fit_site_model(cfg, build_replay(cfg).history, 0.0, ("stay_h",))
    declared, misses_declared = greedy_week(cfg, None)
    believed, misses_believed = greedy_week(cfg, model)
    assert declared["drivers_left_early"] > 10 and declared["left_early_kwh"] > 50  # the site has early leavers
    assert believed["left_early_kwh"] < kept * declared["left_early_kwh"]
    # The promise stays the declared one: no stay that lasted to its declared departure is left short.
    assert believed["controller_kwh"] == 0 and misses_believed == misses_declared == 0
