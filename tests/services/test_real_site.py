"""The aggregator at a real site, without the bus (`AggregatorCore`): drivers as they are, unknowns, local
time, arrivals between decisions, modulating chargers and a purchased curve it is given (docs/design.md §9)."""

from __future__ import annotations

from datetime import datetime
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.wire.messages import EVStatus, ReferenceSchedule
from services.aggregator.core import AggregatorCore
from services.reference_feed.curve import Curve, CurveFeeder

LA = ZoneInfo("America/Los_Angeles")
T0 = datetime(2020, 11, 2, 13, 36, tzinfo=LA).timestamp()  # a Monday in PST, after the fall switch
VALID = 1500.0


def _status(ev: str, t: float, *, seq: int = 0, plugged: bool = True, departure: float | None = None,
            need: float = 4.0, to_full: float | None = 10.0, power: float = 0.0, pmax: float = 7.4,
            **kw) -> EVStatus:
    return EVStatus(seq=seq, time=t, ev_id=ev, station_id=f"st-{ev}", plugged=plugged,
                    departure=departure, energy_needed_kwh=need, energy_to_full_kwh=to_full, power_kw=power,
                    max_power_kw=pmax, **kw)


def _core(policy: str = "latest", case: Case = Case.load, config: Config | None = None) -> AggregatorCore:
    return AggregatorCore(config or Config(), case, make_policy(policy))


def _commands(out) -> dict[str, tuple[float, bool, float]]:
    return {c.ev_id: (c.power_kw, c.forced, c.valid_until) for _, c in out.commands}


def test_a_driver_past_the_declared_departure_is_served_as_due_now_and_counted_once():
    core = _core()
    core.on_status(_status("late", T0, departure=T0 - 1800, need=3.0))  # 30 min over, still needs energy
    core.on_status(_status("calm", T0, departure=T0 + 8 * 3600, need=3.0))
    out = core.control_live(T0, VALID)
    assert out.telemetry.n_min == 1  # `latest` charges only U: the overstayer is in it
    cmds = _commands(out)
    assert cmds["late"][:2] == (7.4, True) and cmds["calm"][:2] == (0.0, False)
    assert out.telemetry.overstays == 1
    core.on_status(_status("late", T0 + 300, seq=1, departure=T0 - 1800, need=2.0))
    assert core.control_live(T0 + 600, VALID).telemetry.overstays == 1  # one stay, one overstay


def test_leaving_early_is_the_drivers_shortfall_not_a_deadline_miss():
    core = _core()
    core.on_status(_status("early", T0, departure=T0 + 4 * 3600, need=5.0))
    core.on_status(_status("due", T0, departure=T0 + 600, need=1.0))
    core.on_status(_status("full", T0, departure=T0 + 600, need=0.0))
    core.control_live(T0, VALID)
    # The statuses that show them gone carry what each stay still lacked.
    core.on_status(_status("early", T0 + 3600, seq=1, plugged=False, need=3.0, to_full=0.0))
    core.on_status(_status("due", T0 + 600, seq=1, plugged=False, need=0.5, to_full=0.0))
    core.on_status(_status("full", T0 + 600, seq=1, plugged=False, need=0.0, to_full=0.0))
    tel = core.control_live(T0 + 3600, VALID).telemetry
    assert (tel.departures, tel.deadline_misses, tel.left_early) == (3, 1, 1)
    assert tel.shortfall_kwh == 0.5 and tel.left_early_kwh == 3.0


def test_unknown_energy_to_full_soc_and_departure_take_the_site_fallbacks():
    core = _core()
    core.on_status(_status("wallbox", T0, departure=None, need=6.0, to_full=None, soc=None))
    tel = core.control_live(T0, VALID).telemetry
    v, s = core.view, core.intake.slot_of["wallbox"]
    assert v.energy_to_full_kwh[s] == Config().fleet.battery_kwh  # an empty battery of the assumed size
    assert v.departure_min[s] == pytest.approx(core.clock.minutes(T0) + 8 * 60)  # the default stay
    assert tel.fallbacks == {"departure": 1, "energy_to_full": 1}
    assert np.isfinite(tel.state["T"]) and tel.n_max == 1
    need_only = Config.model_validate({"site": {"energy_to_full": "need", "default_stay_h": 2}})
    core = _core(config=need_only)
    core.on_status(_status("wallbox", T0, departure=None, need=6.0, to_full=None))
    core.control_live(T0, VALID)
    s = core.intake.slot_of["wallbox"]
    assert core.view.energy_to_full_kwh[s] == 6.0
    assert core.view.departure_min[s] == pytest.approx(core.clock.minutes(T0) + 120)
    # The default stay runs from when the stay began, not from each status.
    core.on_status(_status("wallbox", T0 + 600, seq=1, departure=None, need=5.0, to_full=None))
    core.control_live(T0 + 600, VALID)
    assert core.view.departure_min[s] == pytest.approx(core.clock.minutes(T0) + 120)


@pytest.mark.parametrize(("start_h", "want"), [(12, 0.0), (13, 71.6)])
def test_live_local_time_is_the_sites_wall_clock_after_the_switch(start_h, want):
    """13:36 PST on 2 Nov 2020: the 13–14 h block is on, the 12–13 h one is over; `t` is 13:36 (816 min).
    A fixed −07:00 offset read the instant as 14:36 and ran every block an hour early."""
    profile = np.zeros(24)
    profile[start_h] = 71.6
    core = _core()
    for schedule in CurveFeeder(Curve(daily=(60.0, profile)), Config().time.calendar()).due(T0):
        core.reference.put(*schedule)
    tel = core.control_live(T0, VALID).telemetry
    assert tel.reference_kw == want and tel.state["t"] == 13 * 60 + 36 and "reference" not in tel.flags


def test_without_a_curve_the_aggregator_follows_zero_and_says_so_until_one_comes():
    core = _core("greedy")
    core.on_status(_status("a", T0, departure=T0 + 8 * 3600))
    tel = core.control_live(T0, VALID).telemetry
    assert tel.reference_kw == 0.0 and tel.action == 0 and "no purchased curve" in tel.flags["reference"]
    core.on_reference(ReferenceSchedule(seq=0, time=T0, start=T0 - 600, step_s=900.0, values_kw=[7.4] * 8))
    tel = core.control_live(T0 + 60, VALID).telemetry
    assert tel.reference_kw == 7.4 and tel.action == 1 and "reference" not in tel.flags


def test_an_ev_plugged_in_between_decisions_is_commanded_at_once():
    core = _core()
    # Before any decision too: an arrival is never left on the stations' fail-safe.
    core.on_status(_status("first", T0 - 300, departure=T0 + 8 * 3600))
    assert _commands(core.admit_live(T0 - 300, VALID)) == {"first": (0.0, False, T0 - 300 + VALID)}
    core.control_live(T0, VALID)
    core.on_status(_status("idle", T0 + 60, departure=T0 + 8 * 3600, need=2.0))
    core.on_status(_status("urgent", T0 + 60, departure=T0 + 900, need=4.0))  # 15 min left, 35 min of need
    cmds = _commands(core.admit_live(T0 + 60, VALID))
    assert cmds == {"idle": (0.0, False, T0 + VALID), "urgent": (7.4, True, T0 + VALID)}
    assert core.admit_live(T0 + 70, VALID).commands == []  # commanded once until the next decision


def test_a_modulating_marginal_ev_takes_what_is_left_of_the_curve():
    """22 + 11 kW on/off and a modulating 7.4 kW station (min 4.1) against a 38 kW purchase: greedy charges all
    three, the marginal one at 5 kW — the on/off levels were 33 and 40.4 kW."""
    core = _core("greedy")
    core.on_reference(ReferenceSchedule(seq=0, time=T0, start=T0 - 600, step_s=3600.0, values_kw=[38.0] * 3))
    core.on_status(_status("a", T0, departure=T0 + 2 * 3600, need=30.0, to_full=40.0, pmax=22.0))
    core.on_status(_status("b", T0, departure=T0 + 4 * 3600, need=30.0, to_full=40.0, pmax=11.0))
    core.on_status(_status("c", T0, departure=T0 + 6 * 3600, need=30.0, to_full=40.0, pmax=7.4, min_power_kw=4.1,
                           modulating=True))
    out = core.control_live(T0, VALID)
    cmds = _commands(out)
    assert out.telemetry.action == 3 and cmds["a"][0] == 22.0 and cmds["b"][0] == 11.0
    assert cmds["c"][0] == pytest.approx(5.0)
