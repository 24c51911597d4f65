"""What the aggregator takes as the PV output while its feed is silent: one rule for lockstep and live.

The last sample is held for `PV_HOLD_MIN`, then 0 kW is taken; either degraded case is said in telemetry
(`flags["pv"]`) until a sample is on time again (docs/reliability.md).
"""

from __future__ import annotations

PV_HOLD_MIN = 60.0  # PV feed silent: hold its last value this long (minutes), then 0 kW (our choice)
NO_SAMPLE = "no PV sample yet: 0 kW"


def held_pv_kw(last_kw: float | None, silent_min: float, hold_min: float = PV_HOLD_MIN) -> tuple[float, str | None]:
    """The PV power to take and the telemetry flag (None: the feed is on time).

    `last_kw`: the last sample's power (None: no sample yet); `silent_min`: how long the feed has been silent past
    when a sample was due (≤ 0: on time).
    """
    if last_kw is None:
        return 0.0, NO_SAMPLE
    if silent_min <= 0:
        return last_kw, None
    if silent_min <= hold_min:
        return last_kw, f"feed silent for {silent_min:.0f} min: holding {last_kw:.1f} kW"
    return 0.0, f"feed silent for {silent_min:.0f} min (> {hold_min:g} held): 0 kW"
