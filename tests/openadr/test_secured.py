"""The VEN on a secured router (`evfleet secure-profile --openadr`, docs/security.md): each service with its own user,
the VEN's curve reaches `aggregator --live` (by its query at start, then by its subscription), the VEN reports the
fleet's power from the aggregator's telemetry, and a PV feed's forged curve never reaches the aggregator."""

from __future__ import annotations

import threading
import time

import pytest

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.model.openadr import OpenADRConfig
from common.wire.bus import Keys, free_port, open_session
from common.wire.messages import EVStatus, ReferenceSchedule, Telemetry, decode, encode
from services.aggregator.live import LiveOptions, run_live
from services.openadr_ven.vtn import curve_intervals
from tests.openadr.conftest import STEP, Ven, grid_now, lab_vtn
from tests.services.test_security import SITE, client, generate, profile_router

pytestmark = pytest.mark.slow


def test_the_vens_curve_reaches_the_aggregator_on_a_secured_router_and_a_forged_one_does_not(tmp_path):
    profile = generate(tmp_path, free_port(), "--openadr", stations={"stations": [{"id": "wb-1", "evs": ["ev-1"]}]})
    keys = Keys(SITE)
    tel: list[Telemetry] = []
    stop = threading.Event()
    with (open_session(profile_router(profile)), lab_vtn(poll_s=1, report_s=1) as vt,
          open_session(client(profile, "monitor")) as monitor, open_session(client(profile, "wb-1")) as station,
          open_session(client(profile, "pv_feed")) as pv_feed):
        sub = monitor.declare_subscriber(keys.telemetry, lambda s: tel.append(decode(s.payload.to_bytes(), Telemetry)))

        def ev_1() -> None:  # one EV drawing 3.5 kW: the fleet's power the VEN reports
            seq = 0
            while not stop.wait(0.3):
                seq += 1
                station.put(keys.status("ev-1"), encode(EVStatus(
                    seq=seq, time=time.time(), ev_id="ev-1", station_id="wb-1", plugged=True,
                    departure=time.time() + 8 * 3600, energy_needed_kwh=10.0, energy_to_full_kwh=12.0,
                    power_kw=3.5, max_power_kw=7.0)))

        ven = Ven(client(profile, "openadr_ven"))
        agg = threading.Thread(target=run_live, args=(Config(), client(profile, "aggregator"), Case.load,
                                                      make_policy("greedy"), LiveOptions(period_s=0.4, stop=stop,
                                                                                         query_timeout_s=0.5)))
        try:
            threading.Thread(target=ev_1, daemon=True).start()
            t0 = grid_now()
            eid = vt.call(vt.vtn.send, SITE, curve_intervals(t0, STEP, [12.5] * 6))
            ven.start(vt.vtn.url, OpenADRConfig(retry_s=0.2), name=SITE)
            ven.wait(lambda: vt.vtn.opts.get(eid) == "optIn", what="the VEN's answer to the event")
            # The aggregator starts after the VEN published: the curve it first follows is the answer to its query.
            agg.start()
            ven.wait(lambda: bool(tel), what="the aggregator's telemetry")
            assert tel[0].reference_kw == 12.5 and "reference" not in tel[0].flags, tel[0]
            ven.wait(lambda: 3.5 in [v for _, v in vt.vtn.reports.get(SITE, [])], what="a report of the fleet's 3.5 kW")

            # A PV feed may not publish the curve: a forgery, valid and newer, would be followed at the next step.
            forged_at = time.time()
            pv_feed.put(keys.reference, encode(ReferenceSchedule(seq=1, time=forged_at, start=t0, step_s=STEP,
                                                                 values_kw=[99.0] * 6)))
            ven.wait(lambda: sum(t.time > forged_at for t in tel) >= 3, what="three control steps after the forgery")
            # Positive control on the same key: the VTN's modification, through the VEN, is followed.
            vt.call(vt.vtn.modify, SITE, eid, [20.0] * 6)
            ven.wait(lambda: any(t.reference_kw == 20.0 for t in tel), what="the modified setpoint in the telemetry")
            assert all(t.reference_kw != 99.0 for t in tel)
        finally:
            stop.set()
            if agg.is_alive():
                agg.join(10)
            counts = ven.finish() if ven.thread is not None else {}
            sub.undeclare()
    assert counts["opt_in"] == 2 and counts["modified"] == 1  # the event and its modification, each opted in
