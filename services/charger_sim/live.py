"""`charger-sim --live`: the simulated stations on the site's wall clock, for `aggregator --live` (no tick, no ack).

At each simulation step's instant of the site's clock (`services.clock.SiteClock`, sped up in tests and demos):
charge the step that just ended under the commands received meanwhile (a command that lapsed, or none: full
power, the fail-safe), apply the departures and arrivals due now, and publish every EV's status — its
`power_kw` the mean over the step that just ended, as `EVStatus` says. Commands are applied as they come;
nothing waits for the aggregator, as real stations would not. The queryable answers with the statuses last
published (an aggregator that (re)starts recovers the fleet at once), the purchased curve of the simulated
site is published (and served) at the start, and a sessions replay writes its real-driver figures at the end.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

from common.model.config import Case, Config
from common.wire.bus import BusConfig, Inbox, Keys, open_session, subscribe, undeclare_all
from common.wire.columns import ChargeCommandColumns
from common.wire.messages import ChargeCommand, ChargeCommandBatch
from services.charger_sim.service import SERVICE, LastStatuses, Stations, _drain, publish_per_ev
from services.clock import SiteClock
from services.reference_feed.service import ReferencePublisher


@dataclass
class LiveStationOptions:
    days: int
    clock: SiteClock
    gateway_id: str = "sim"
    reference_case: Case | None = None  # as SimOptions: the case whose curve the simulated site publishes
    sessions_out: Path | None = None
    stop: threading.Event | None = None


def run_live_stations(config: Config, bus: BusConfig, opts: LiveStationOptions) -> dict:
    """Run `opts.days` local days of the simulated site on `opts.clock`; return its counters."""
    st = Stations(config)
    keys = Keys(bus.site)
    total = config.time.calendar().day_start_step(opts.days)
    inbox = Inbox(SERVICE, rejected=st.rejected, skew_s=config.clock_skew_s())
    last = LastStatuses()
    case = opts.reference_case if opts.reference_case is not None else config.case
    stop = opts.stop or threading.Event()
    stats = {"steps": 0, "statuses": 0, "departures": 0, "deadline_misses": 0, "shortfall_kwh": 0.0}
    seq = 0
    with open_session(bus) as session:
        subs = [subscribe(session, keys.all_cmd, inbox, ChargeCommand, "cmd", bulk=True),
                subscribe(session, keys.gateway_cmd(opts.gateway_id), inbox,
                          (ChargeCommandBatch, ChargeCommandColumns), "batch")]
        queryable = session.declare_queryable(keys.all_status, last.on_query)
        reference = ReferencePublisher(session, keys) if case is not Case.pv else None
        tokens = [session.liveliness().declare_token(keys.alive(SERVICE)),
                  session.liveliness().declare_token(keys.station_alive(opts.gateway_id))]
        try:
            if reference is not None:
                from common.sim.simulator import REFERENCE_DAYS_AHEAD, simulated_reference

                reference.publish(*simulated_reference(config, case, 0, opts.days + REFERENCE_DAYS_AHEAD),
                                  now_s=opts.clock.now())
            for k in range(total + 1):
                t_k = st.clock.step_epoch(k)
                if not opts.clock.wait_until(t_k, stop):
                    break
                if k > 0:
                    _drain(inbox, st)  # the commands of the step that ended, as they came
                    st.charge()
                    stats["steps"] += 1
                departed, _ = st.fleet.advance_events()
                stats["departures"] += departed.count
                stats["deadline_misses"] += departed.misses
                stats["shortfall_kwh"] += departed.shortfall_kwh
                seq, n = publish_per_ev(session, keys, st, seq, last)
                stats["statuses"] += n
                inbox.new_window(t_k)
        finally:
            undeclare_all(tokens, reference, queryable, subs)
    st.finish(opts.days, opts.sessions_out, stats)
    return stats
