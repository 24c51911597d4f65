"""Simulated minutes ↔ epoch seconds on the wire, and pacing for `--speed X`."""

from __future__ import annotations

import time

from common.model.config import Config


class SimClock:
    """Simulated minute m is epoch second `epoch + 60 m` (docs/design.md §2); exact for whole minutes."""

    def __init__(self, config: Config) -> None:
        self.epoch_s = config.time.local_epoch().timestamp()
        self.step_min = config.time.sim_step_min
        self.steps_per_day = config.time.steps_per_day

    def epoch(self, minutes: float) -> float:
        return self.epoch_s + minutes * 60.0

    def minutes(self, epoch_s: float) -> float:
        return (epoch_s - self.epoch_s) / 60.0

    def step_epoch(self, step: int) -> float:
        return self.epoch(step * self.step_min)

    def step_of(self, epoch_s: float) -> int:
        return round(self.minutes(epoch_s) / self.step_min)


class Pacer:
    """Holds a loop to `speed`× real time (0: as fast as possible)."""

    def __init__(self, step_s: float, speed: float) -> None:
        self.period = step_s / speed if speed > 0 else 0.0
        self.t0 = time.monotonic()

    def wait(self, step: int) -> None:
        if self.period <= 0:
            return
        delay = self.t0 + step * self.period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
