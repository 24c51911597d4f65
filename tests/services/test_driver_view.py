"""The aggregator applies a status's `driver_id` into its view (`FleetView.driver_id`): from single statuses, rows
and a gateway's columns, the driver known at plug-in for the whole stay, and the history records it."""

from __future__ import annotations

import numpy as np

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.wire import fast
from common.wire.columns import EVStatusColumns, f64_bytes, u8_bytes
from common.wire.messages import EVStatus, encode
from services.aggregator.core import AggregatorCore

NOW = 1.7e9


def _status(ev: str, driver: str | None, plugged: bool = True, t: float = NOW) -> EVStatus:
    return EVStatus(seq=1, time=t, ev_id=ev, station_id="s-" + ev, plugged=plugged, departure=t + 3600,
                    energy_needed_kwh=4.0, energy_to_full_kwh=6.0, power_kw=0.0, max_power_kw=5.0, driver_id=driver)


def _drivers(core: AggregatorCore) -> dict[str, str | None]:
    return {e: core.view.driver_id[s] for e, s in core.intake.slot_of.items()}


def test_the_view_knows_the_driver_of_each_stay_from_every_status_format():
    core = AggregatorCore(Config(), Case.pv, make_policy("uncontrolled"), None)
    core.on_status(_status("ev-1", "000000428"))
    core.on_status(_status("ev-2", None))
    rows = fast.status_rows(["k3"], [encode(_status("ev-3", "d-3"))])
    core.on_status_rows(rows)
    core.on_status_columns(EVStatusColumns(
        seq=1, time=NOW, gateway_id="gw", ev_id=["ev-4", "ev-5"], station_id=["s4", "s5"],
        plugged=u8_bytes(np.ones(2)), departure=f64_bytes(np.full(2, NOW + 3600)),
        energy_needed_kwh=f64_bytes(np.ones(2)), energy_to_full_kwh=f64_bytes(np.full(2, 2.0)),
        power_kw=f64_bytes(np.zeros(2)), max_power_kw=f64_bytes(np.full(2, 5.0)), soc=f64_bytes(np.full(2, np.nan)),
        driver_id=["tok-4", None]))
    core.control_live(NOW, validity_s=90.0)
    assert _drivers(core) == {"ev-1": "000000428", "ev-2": None, "ev-3": "d-3", "ev-4": "tok-4", "ev-5": None}
    # What was known at plug-in counts for the stay; the next stay has its own.
    core.on_status(_status("ev-1", "someone-else", t=NOW + 60))
    core.control_live(NOW + 60, validity_s=90.0)
    assert _drivers(core)["ev-1"] == "000000428"
    core.on_status(_status("ev-1", None, plugged=False, t=NOW + 120))
    core.control_live(NOW + 120, validity_s=90.0)
    core.on_status(_status("ev-1", "d-9", t=NOW + 180))
    core.control_live(NOW + 180, validity_s=90.0)
    assert _drivers(core)["ev-1"] == "d-9"
