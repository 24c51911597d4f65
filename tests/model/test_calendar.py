"""The site's calendar (docs/design.md §2): local days and wall-clock time with daylight saving (zoneinfo)."""

from __future__ import annotations

from datetime import datetime
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from common.model.config import Config, ConfigError

LA = ZoneInfo("America/Los_Angeles")


def _calendar(epoch: str, **time):
    return Config.model_validate({"time": {"epoch": epoch, **time}}).time.calendar()


def test_the_default_runs_cross_no_switch_and_keep_the_fixed_offset():
    """April 1 + 76 days (the results' longest horizon): every day is 1440 min and its minute of the day is
    m − 1440 d, exactly what the fixed offset of the epoch gave."""
    cal = Config().time.calendar()
    for d in range(77):
        assert cal.day_start_min(d) == 1440 * d and cal.steps_in_day(d) == 144
        assert np.array_equal(cal.local_steps(d), np.arange(144))
    for m in (0, 10, 1430, 1440 * 40 + 617, 1440 * 76 + 1439):
        assert cal.minute_of_day(m) == m % 1440 and cal.day_of_min(m) == m // 1440


@pytest.mark.parametrize(("epoch", "minutes", "skipped_or_repeated"), [
    ("2020-03-07T00:00:00", 1380, "skipped"),  # 2020-03-08: 02:00 PST → 03:00 PDT
    ("2020-10-31T00:00:00", 1500, "repeated"),  # 2020-11-01: 02:00 PDT → 01:00 PST
])
def test_both_2020_switches(epoch, minutes, skipped_or_repeated):
    cal = _calendar(epoch)
    assert [cal.day_minutes(d) for d in range(3)] == [1440, minutes, 1440]
    assert cal.steps_in_day(1) == minutes // 10 and cal.day_start_step(2) == (1440 + minutes) // 10
    start = cal.day_start_min(1)
    # Every step's instant is real time; its minute of the day is what a clock on the wall shows.
    for i in range(cal.steps_in_day(1)):
        m = start + 10 * i
        wall = datetime.fromtimestamp(cal.epoch_s + 60 * m, LA)
        assert cal.minute_of_day(m) == wall.hour * 60 + wall.minute
        assert cal.day_of_min(m) == 1 and cal.day_step(m // 10) == (1, i)
    local = cal.local_steps(1)
    if skipped_or_repeated == "skipped":
        assert 12 not in local[12:] and list(local[11:13]) == [11, 18]  # 01:50, then 03:00
    else:
        assert list(local[6:18]) == list(range(6, 12)) * 2  # 01:00–01:50 twice
    assert cal.minute_of_day(cal.day_start_min(2)) == 0.0  # the next day starts at local midnight
    # The commute's wall-clock times land on the right instants: 07:30 is 7.5 h of wall clock.
    at_730 = cal.local_to_min(1, np.array([450]))[0]
    assert cal.minute_of_day(at_730) == 450 and at_730 - start == 450 + (minutes - 1440)


def test_a_skipped_wall_time_reads_with_the_offset_before_the_switch():
    cal = _calendar("2020-03-07T00:00:00")
    start = cal.day_start_min(1)
    assert cal.local_to_min(1, np.array([150]))[0] == start + 150  # 02:30 does not exist: it is 03:30 PDT
    assert cal.minute_of_day(start + 150) == 210


def test_fit_day_cuts_or_pads_the_24_hour_pv_day():
    cal = _calendar("2020-03-07T00:00:00")
    day = np.arange(144.0)
    assert np.array_equal(cal.fit_day(day, 0), day) and np.array_equal(cal.fit_day(day, 1), day[:138])
    fall = _calendar("2020-10-31T00:00:00")
    assert fall.fit_day(day, 1).size == 150 and np.all(fall.fit_day(day, 1)[144:] == 0)


def test_a_site_elsewhere_starts_at_its_own_midnight_and_days_must_be_whole_control_steps():
    cfg = Config.model_validate({"time": {"timezone": "Europe/Berlin"}})
    assert cfg.time.local_epoch().isoformat() == "2020-04-01T00:00:00+02:00"
    cal = _calendar("2020-03-07T00:00:00", sim_step_min=10, control_step_min=40)
    with pytest.raises(ConfigError, match="not a whole number of control steps"):
        cal.steps_in_day(1)  # 1380 min is not a multiple of 40
