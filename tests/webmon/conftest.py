"""Helpers of the web monitor's tests: telemetry and statuses built by hand (the CLI in process: tests/conftest.py)."""

from __future__ import annotations

from common.model.config import Config
from common.wire.messages import Telemetry
from services.monitor import BusEvent

EPOCH = Config().time.calendar().epoch_s  # simulated step k starts at EPOCH + 600 k


def telemetry(step: int, fleet: float, pv: float | None = 10.0, reference: float | None = None, day: int | None = None,
              **extra: object) -> Telemetry:
    fields = dict(seq=step + 1, time=EPOCH + 600.0 * step, step=step, day=step // 144 if day is None else day,
                  state={"t": float(step % 144 * 10)}, action=3, n_min=1, n_max=6, fleet_kw=fleet, pv_kw=pv,
                  reference_kw=reference, reward=min(pv or 0.0, fleet) if reference is None else
                  -(reference - fleet) ** 2, forced=1, n_plugged=6, n_charging=3, policy="greedy")
    fields.update(extra)
    return Telemetry(**fields)


def event(tag: str, message: object, at: float = 1e9) -> BusEvent:
    return BusEvent(tag, f"evfleet/t/{tag}", message, at)

