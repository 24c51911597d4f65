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


class SiteClock:
    """The site's wall clock, optionally sped up: `speed`× the real one, reading `origin_site_s` at the real
    instant `origin_wall_s` (both epoch s).

    A real site runs at speed 1 (the real clock). A simulated site on the wall clock (`charger-sim --live`, the
    tests) runs fast so that days pass in seconds; its stations and its aggregator share one clock by being given
    the same speed and origin (`--clock-speed`, `--clock-origin`)."""

    def __init__(self, speed: float = 1.0, origin_wall_s: float | None = None,
                 origin_site_s: float | None = None) -> None:
        if not speed > 0:
            raise ValueError(f"a clock speed must be positive, not {speed}")
        self.speed = float(speed)
        wall = time.time() if origin_wall_s is None else float(origin_wall_s)
        self.origin_wall_s = wall
        self.origin_site_s = wall if origin_site_s is None else float(origin_site_s)

    @property
    def real(self) -> bool:
        return self.speed == 1.0 and self.origin_site_s == self.origin_wall_s

    def now(self) -> float:
        return self.origin_site_s + (time.time() - self.origin_wall_s) * self.speed

    def wall_seconds(self, site_s: float) -> float:
        """Real seconds that `site_s` seconds of the site's clock take."""
        return site_s / self.speed

    def wait_until(self, site_s: float, stop: object = None) -> bool:
        """Sleep until the site's clock reads `site_s`; False when `stop` (a threading.Event) was set first."""
        while True:
            left = (site_s - self.now()) / self.speed
            if left <= 0:
                return True
            if stop is not None:
                if stop.wait(min(left, 0.5)):  # type: ignore[attr-defined]
                    return False
            else:
                time.sleep(min(left, 0.5))
