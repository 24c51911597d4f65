"""What stations report about their EVs: the one interface between the physical fleet and the aggregator.

The simulated fleet (`common.model.fleet.Fleet.report`) and the aggregator's decoding of bus
messages both produce a `Report`; the aggregator's `FleetView` (`common.control.observation`)
applies it. Nothing else of the fleet's hidden state crosses this line.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Below this an energy is zero: float noise from 5%-steps must not create a phantom need (or miss).
ENERGY_EPS_KWH = 1e-6


@dataclass(frozen=True)
class Report:
    """What stations report at one instant, one entry per EV.

    Energies and departure are meaningful only where `plugged`: an EV on the road reports
    nothing — except `energy_needed_kwh`, which for an unplugged EV is what its last stay still
    lacked when it left (0 when it reached its target), so that a departure's shortfall is
    measured from the report that shows it gone. `soc` is informative only (NaN where a station
    cannot read it); the state never uses it. `min_power_kw` and `modulating` describe the
    station (None: 0 kW and on/off, the paper's chargers). `station_id` and `driver_id` name the
    station and the driver (an id token) where known, per EV (None: not reported); the driver model
    reads them at plug-in (docs/design.md §9.7).

    A real station's gateway may say that a station does not do as told (docs/ocpp.md, the closed loop):
    `not_following` — it draws beyond the limit in force, so its metered `power_kw` is a load the
    aggregator cannot move; `not_drawing` — its EV takes nothing under a positive limit while it still
    needs energy. None: every station follows (the simulator's, the paper's).
    """

    plugged: np.ndarray
    departure_min: np.ndarray  # absolute simulated minutes
    energy_needed_kwh: np.ndarray  # to the stay's target
    energy_to_full_kwh: np.ndarray
    max_power_kw: np.ndarray
    soc: np.ndarray
    min_power_kw: np.ndarray | None = None
    modulating: np.ndarray | None = None
    station_id: list[str] | None = None
    driver_id: list[str | None] | None = None
    power_kw: np.ndarray | None = None  # metered mean power of the interval (what a non-follower draws)
    not_following: np.ndarray | None = None
    not_drawing: np.ndarray | None = None
