"""The simulator across both 2020 daylight-saving switches (docs/design.md §2): steps are real time, days
and the time of day are the site's local ones — commute, purchased blocks and the state's `t` on the wall
clock, PV from the sun at each real instant."""

from __future__ import annotations

import numpy as np
import pytest

from common.control.registry import make_policy
from common.model.commute import draw_day
from common.model.config import Case, Config
from common.model.fleet import Fleet
from common.model.pv import clear_sky_kw
from common.sim.simulator import FleetSim, simulate

SPRING, FALL = "2020-03-07T00:00:00", "2020-10-31T00:00:00"  # day 1 is the switch day


def _config(epoch: str, n: int = 20) -> Config:
    return Config.model_validate({"seed": 1, "time": {"epoch": epoch}}).with_fleet_size(n)


@pytest.mark.parametrize(("epoch", "steps", "block_end"), [(SPRING, 138, 30), (FALL, 150, 42)])
def test_a_switch_day_has_its_hours_and_buys_by_the_wall_clock(epoch, steps, block_end):
    """Day 1 has 23 or 25 hours of steps; the 00:00–06:00 block ends at 06:00 on the wall (30 or 42 steps
    after local midnight), and the day's purchased energy is one hour less or more."""
    cfg = _config(epoch)
    r = simulate(cfg, make_policy("greedy"), 3, Case.load)
    t = r.trace
    assert [int((t["day"] == d).sum()) for d in range(3)] == [144, steps, 144]
    day1 = t["signal_kw"][t["day"] == 1]
    assert day1[block_end - 1] > 0 and day1[block_end] == 0
    hours = (steps - 144) / 6  # −1 or +1: an hour of the night block's kW not bought, or bought twice
    assert r.days[1].reference_kwh == pytest.approx(r.days[0].reference_kwh + hours * day1[0])
    assert all(d.deadline_misses == 0 for d in r.days)


@pytest.mark.parametrize("epoch", [SPRING, FALL])
def test_drivers_keep_their_wall_clock_times(epoch):
    cfg = _config(epoch)
    fleet, cal = Fleet(cfg), cfg.time.calendar()
    for d in range(3):
        wall = draw_day(cfg, fleet.params, d)  # the commute model's times: wall-clock minutes of day d
        sched = fleet._schedule(d)
        for name in ("home_departure", "work_arrival", "work_departure", "home_arrival"):
            local = np.array([cal.minute_of_day(m) for m in getattr(sched, name)])
            assert np.array_equal(local, getattr(wall, name) - 1440 * d), (d, name)
            assert all(cal.day_of_min(m) == d for m in getattr(sched, name))


@pytest.mark.parametrize(("epoch", "shift"), [(SPRING, 6), (FALL, -6)])
def test_the_sun_keeps_real_time(epoch, shift):
    """Sunrise moves an hour later on the wall clock after the spring switch and earlier after the fall one."""
    cfg = _config(epoch)
    cal = cfg.time.calendar()
    rise = [int(np.flatnonzero(cal.fit_day(clear_sky_kw(cfg, d), d) > 0)[0]) for d in range(3)]
    assert abs(rise[1] - rise[0]) <= 1 and rise[2] - rise[0] in (shift - 1, shift, shift + 1)


@pytest.mark.parametrize(("epoch", "t"), [(SPRING, 180.0), (FALL, 60.0)])
def test_the_state_reads_the_wall_clock(epoch, t):
    """Two hours after local midnight on the switch day the clock shows 03:00 (spring) or 01:00 (fall)."""
    cfg = _config(epoch, 8)
    sim = FleetSim(cfg, Case.load)
    d = sim.reset()
    target = cfg.time.calendar().day_start_min(1) + 120
    while d.now_min < target:
        d, _, _ = sim.step(d.n_min)
    assert d.now_min == target and d.state[0] == t
