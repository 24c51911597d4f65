"""The purchased curve as the aggregator knows it: schedules received, on the simulation-step grid.

A site buys its curve (docs/design.md §5.2, §8): a day-ahead schedule of kW values from a start
instant at a fixed step, published on `evfleet/<site>/reference` (`ReferenceSchedule`), given in a
file, or — for the simulated fleet — built from the case's reference by the simulator side. The
aggregator never computes it. `ReferenceCurve` holds what it has received as one kW value per
simulation step of the epoch's grid (step k is `[epoch + k δs, epoch + (k+1) δs)`): a step's value
is the schedule's mean over it. A later schedule replaces the steps it covers whole and keeps the
rest, so an intraday update of the afternoon leaves the morning as bought. A step no schedule has
covered is unknown (NaN): the controller then follows 0 kW and says so (telemetry flag
`reference`).
"""

from __future__ import annotations

import numpy as np

from common.model.config import Calendar

# The most steps a curve holds (memory: 8 MB); a schedule far from what is held replaces it.
MAX_STEPS = 1_000_000


class ReferenceCurve:
    """kW per simulation step from the schedules received (NaN where none covers a step)."""

    def __init__(self, epoch_s: float, step_s: float) -> None:
        self.epoch_s, self.step_s = float(epoch_s), float(step_s)
        self._k0 = 0  # absolute step of _v[0]
        self._v = np.zeros(0)
        self._followed: np.ndarray | None = None  # `_v` with 0 for NaN, made when first read (`followed`)
        self.updates = 0  # schedules applied

    def put(self, start_s: float, step_s: float, values_kw: np.ndarray | list[float]) -> int:
        """Apply a schedule: `values_kw[i]` holds over `[start_s + i·step_s, start_s + (i+1)·step_s)`.

        Returns how many simulation steps it set. A step the schedule covers only in part keeps its
        previous value (a schedule on another grid sets the steps inside it).
        """
        v = np.asarray(values_kw, dtype=np.float64)
        if v.size == 0 or step_s <= 0:
            return 0
        end_s = start_s + v.size * step_s
        first = int(np.ceil((start_s - self.epoch_s) / self.step_s - 1e-9))
        last = int(np.floor((end_s - self.epoch_s) / self.step_s + 1e-9))  # exclusive
        if last <= first:
            return 0
        offset = (start_s - self.epoch_s) / self.step_s
        if step_s == self.step_s and offset == round(offset):
            # The same grid (the simulator's and most files'): the values themselves, bit for bit.
            values = v[first - round(offset): last - round(offset)]
        else:
            values = _step_means(start_s, step_s, v, self.epoch_s + np.arange(first, last + 1) * self.step_s)
        self._write(first, values)
        self.updates += 1
        return last - first

    def _write(self, k: int, values: np.ndarray) -> None:
        self._followed = None
        if self._v.size == 0:
            self._k0, self._v = k, values.copy()
            return
        lo, hi = min(self._k0, k), max(self._k0 + self._v.size, k + values.size)
        lo = max(lo, min(k, hi - MAX_STEPS))  # a schedule far from the rest: the rest beyond the cap goes
        if lo != self._k0 or hi != self._k0 + self._v.size:
            grown = np.full(hi - lo, np.nan)
            a, b = max(lo, self._k0), min(hi, self._k0 + self._v.size)
            if b > a:
                grown[a - lo: b - lo] = self._v[a - self._k0: b - self._k0]
            self._k0, self._v = lo, grown
        self._v[k - self._k0: k - self._k0 + values.size] = values

    def steps(self, k: int, n: int) -> np.ndarray:
        """kW of absolute steps k … k+n−1 (NaN where unknown)."""
        out = np.full(max(0, n), np.nan)
        lo, hi = max(k, self._k0), min(k + n, self._k0 + self._v.size)
        if hi > lo:
            out[lo - k: hi - k] = self._v[lo - self._k0: hi - self._k0]
        return out

    def followed(self, k: int, n: int) -> np.ndarray:
        """kW of absolute steps k … k+n−1 with 0 where unknown (`np.nan_to_num(steps(k, n), nan=0.0)`): what a
        controller follows. Read-only, and a view of the curve where it covers the steps: a decision reads
        three windows of it, and the curve changes once a day or so."""
        if self._followed is None:
            self._followed = np.nan_to_num(self._v, nan=0.0)
            self._followed.flags.writeable = False
        lo = k - self._k0
        if lo >= 0 and lo + n <= self._v.size:
            return self._followed[lo: lo + n]
        out = np.zeros(max(0, n))
        a, b = max(k, self._k0), min(k + n, self._k0 + self._v.size)
        if b > a:
            out[a - k: b - k] = self._followed[a - self._k0: b - self._k0]
        out.flags.writeable = False
        return out

    def covers(self, k: int, n: int) -> bool:
        """Whether every step k … k+n−1 is known."""
        return bool(n <= 0 or not np.isnan(self.steps(k, n)).any())

    def known_until(self, k: int) -> int:
        """The first step at or after k that is not known (k itself when k is not known)."""
        if not self._k0 <= k < self._k0 + self._v.size:
            return k
        unknown = np.flatnonzero(np.isnan(self._v[k - self._k0:]))
        return k + int(unknown[0]) if unknown.size else self._k0 + self._v.size

    def forget_before(self, k: int) -> None:
        """Drop the steps before k (they are history)."""
        if k > self._k0 and self._v.size:
            cut = min(k - self._k0, self._v.size)
            self._v, self._k0 = self._v[cut:], self._k0 + cut
            self._followed = None


def _step_means(start_s: float, step_s: float, v: np.ndarray, edges_s: np.ndarray) -> np.ndarray:
    """Means of the piecewise-constant schedule over the intervals between consecutive `edges_s` (a value
    itself where an interval lies inside one of the schedule's)."""
    cum = np.concatenate([[0.0], np.cumsum(v * step_s)])  # energy (kW·s) from start_s to each boundary

    def energy(t: np.ndarray) -> np.ndarray:
        x = np.clip((t - start_s) / step_s, 0.0, v.size)
        i = np.minimum(np.floor(x).astype(np.int64), v.size - 1)
        return cum[i] + (x - i) * step_s * v[i]

    a, b = edges_s[:-1], edges_s[1:]
    first = np.clip(np.floor((a - start_s) / step_s + 1e-9).astype(np.int64), 0, v.size - 1)
    last = np.clip(np.ceil((b - start_s) / step_s - 1e-9).astype(np.int64) - 1, 0, v.size - 1)
    e = energy(edges_s)
    return np.where(first == last, v[first], np.diff(e) / (b - a))


def daily_schedule(calendar: Calendar, profile_kw: np.ndarray, profile_step_min: float, first_day: int,
                   days: int) -> tuple[float, float, np.ndarray]:
    """A daily profile on the site's wall clock (24 h from the day's local start, at `profile_step_min`) as one
    schedule on the simulation-step grid over local days `first_day` … `first_day + days − 1`:
    (start epoch s, step s, kW per step).

    Each step reads the profile at its own wall-clock time, so across a daylight-saving switch the
    hour the clocks skip is not bought and the hour they repeat is bought twice (docs/design.md §2).
    """
    profile = np.asarray(profile_kw, dtype=np.float64)
    step = calendar.step_min
    if abs(profile.size * profile_step_min - 1440.0) > 1e-6:
        raise ValueError(f"a daily profile covers 24 h, not {profile.size} × {profile_step_min:g} min")
    if profile_step_min == step:
        per_step = profile
    else:
        edges = np.arange(0, 1440 + step, step, dtype=np.float64) * 60.0
        per_step = _step_means(0.0, profile_step_min * 60.0, profile, edges)
    values = np.concatenate([per_step[calendar.local_steps(d)] for d in range(first_day, first_day + days)])
    start_s = calendar.epoch_s + calendar.day_start_min(first_day) * 60.0
    return start_s, step * 60.0, values
