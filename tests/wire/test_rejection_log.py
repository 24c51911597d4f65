"""Issue 17: every rejected message is logged at a bounded rate where it is counted (reliability.md).

`key_mismatch` and the other checks the loops make themselves (`unknown_feed`, `unknown_ev`) were
counted in telemetry but never logged; they share the inbox's counts, and now its log.
"""

from __future__ import annotations

import msgpack

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.sim.simulator import simulated_daily_kwh
from common.wire.bus import Inbox
from common.wire.guard import RateLimitedLog, Rejections
from common.wire.messages import ChargeCommand, EVStatus, PVSample, decode
from services.aggregator.core import AggregatorCore
from services.aggregator.service import take_pv, take_statuses
from services.charger_sim.service import Stations, _apply

B = "evfleet/t"


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _status(ev: str, seq: int) -> EVStatus:
    return EVStatus(seq=seq, time=600.0, ev_id=ev, station_id="wb-1", plugged=False, energy_needed_kwh=0.0,
                    energy_to_full_kwh=1.0, power_kw=0.0, max_power_kw=5.0)


def _core_and_log() -> tuple[AggregatorCore, list[str], Clock]:
    config = Config(seed=1).with_fleet_size(4)
    core = AggregatorCore(config, Case.load, make_policy("greedy"), simulated_daily_kwh(config))
    lines: list[str] = []
    clock = Clock()
    Inbox("aggregator", rejected=core.rejected, log=RateLimitedLog("aggregator", write=lines.append, clock=clock))
    return core, lines, clock


def test_the_aggregators_own_rejections_are_logged_with_their_source():
    core, lines, _ = _core_and_log()
    assert take_statuses(core, "status", f"{B}/ev/ev-1/status", _status("ev-2", 0)) == {}
    take_pv(core, "site", f"{B}/pv/roof", PVSample(seq=0, time=0.0, feed_id="roof", power_kw=1.0, interval_s=600.0),
            live=True)
    assert core.rejected.snapshot() == {"key_mismatch": 1, "unknown_feed": 1}
    assert len(lines) == 2
    assert lines[0].startswith(f"aggregator: rejected 1 message(s) (key_mismatch); latest on {B}/ev/ev-1/status: ")
    assert "ev-2" in lines[0]
    assert lines[1].startswith(f"aggregator: rejected 1 message(s) (unknown_feed); latest on {B}/pv/roof: ")
    # A status on its own key is no rejection, and no line (the control of the checks above).
    assert take_statuses(core, "status", f"{B}/ev/ev-2/status", _status("ev-2", 1)) == {600.0: 1}
    assert len(lines) == 2 and core.rejected.snapshot() == {"key_mismatch": 1, "unknown_feed": 1}


def test_a_flood_of_key_mismatches_is_one_line_per_interval_with_the_count():
    core, lines, clock = _core_and_log()
    for i in range(1000):
        clock.now = i * 0.009  # 1,000 forged statuses in 9 s
        take_statuses(core, "status", f"{B}/ev/ev-1/status", _status("ev-2", i))
    assert len(lines) == 1 and core.rejected.snapshot() == {"key_mismatch": 1000}
    clock.now = 10.5
    take_statuses(core, "status", f"{B}/ev/ev-1/status", _status("ev-2", 1000))
    assert len(lines) == 2 and "rejected 1000 message(s) (key_mismatch)" in lines[1]


def test_the_stations_own_rejections_are_logged_too():
    st = Stations(Config(seed=1).with_fleet_size(3))
    lines: list[str] = []
    Inbox("charger_sim", rejected=st.rejected, log=RateLimitedLog("charger_sim", write=lines.append))
    cmd = ChargeCommand(seq=0, time=0.0, ev_id=st.ids[1], power_kw=5.0, forced=False, valid_until=900.0)
    assert _apply(st, "cmd", f"{B}/cmd/{st.ids[0]}", cmd) == 0  # a command on another EV's key
    stranger = decode(msgpack.packb(cmd.model_dump() | {"ev_id": "ev-99"}), ChargeCommand)
    assert _apply(st, "cmd", f"{B}/cmd/ev-99", stranger) == 1  # counted for the ack, not applied
    assert st.rejected.snapshot() == {"key_mismatch": 1, "unknown_ev": 1}
    assert [line.split(";")[0] for line in lines] == ["charger_sim: rejected 1 message(s) (key_mismatch)",
                                                      "charger_sim: rejected 1 message(s) (unknown_ev)"]
    assert f"latest on {B}/cmd/{st.ids[0]}" in lines[0] and f"latest on {B}/cmd/ev-99" in lines[1]


def test_rejections_without_a_log_only_count_and_an_inbox_gives_them_its_own():
    r = Rejections()
    r.add("unknown_ev", 3)
    assert r.snapshot() == {"unknown_ev": 3}
    lines: list[str] = []
    inbox = Inbox("x", rejected=r, log=RateLimitedLog("x", write=lines.append))
    assert r.log is inbox.log
    r.add("unknown_ev", 2, source=f"{B}/gateway/gw/cmd", detail="two EVs we do not have")
    assert lines == [f"x: rejected 2 message(s) (unknown_ev); latest on {B}/gateway/gw/cmd: two EVs we do not have"]
