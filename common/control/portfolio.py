"""One purchased curve for many sites: each control step's portfolio kW split across the sites (docs/design.md §8.2).

A site can take, over the next control step, between the power of its critical EVs and of every EV that can
charge (`band_kw`: `n_min … n_max` at their max, within the site's limit); what it still needs (`need_kwh`) says
how much it must take sooner or later. Each site starts from its share — its fixed share (its part of the
expected energy) moved `NEED_WEIGHT` of the way towards its part of the energy the sites' plugged EVs still need —
brought into its band; a site that must take more than its share, or cannot take all of it, leaves the difference
to the others: more goes to those that still need the most, less comes from those with the most room above their
least (water-filling). A portfolio kW below the sites' least together, or above their most, cannot be met: each
site is then asked for its least (its most) scaled so that the references still sum to the portfolio's kW. Every
site takes at least its least anyway; asking no more keeps a site whose band has moved since (the split works
from telemetry one control step old) from charging EVs the curve has no room for.
"""

from __future__ import annotations

import numpy as np

# How far each site's share moves from its fixed share towards its part of the energy still needed (0: fixed
# shares, 1: by need alone). Tuned on benchmarks/bench_portfolio.py seeds 100–147 (docs/design.md §8.2).
NEED_WEIGHT = 0.3


def need_shares(shares: np.ndarray, need_kwh: np.ndarray, need_weight: float = NEED_WEIGHT) -> np.ndarray:
    """The fixed `shares` moved `need_weight` of the way towards each site's part of Σ need (sums to 1 when the
    shares do); the fixed shares when nobody needs anything."""
    s = np.asarray(shares, dtype=np.float64)
    need = np.maximum(np.asarray(need_kwh, dtype=np.float64), 0.0)
    total = float(need.sum())
    if total <= 0 or need_weight <= 0:
        return s
    return (1.0 - need_weight) * s + need_weight * need / total


def split_kw(total_kw: float, least_kw: np.ndarray, most_kw: np.ndarray, need_kwh: np.ndarray,
             shares: np.ndarray, need_weight: float = NEED_WEIGHT) -> np.ndarray:
    """Each site's reference kW: its share (`need_shares`) of `total_kw` brought into its band [least, most],
    and what that leaves over (or short) moved to the sites that can take it (or give it up): more by the energy
    each still needs, less by the room each has above its least. Within every band and summing to the total when
    Σ least ≤ total ≤ Σ most; otherwise the least (most) of each, scaled to sum to the total."""
    lo = np.asarray(least_kw, dtype=np.float64)
    hi = np.maximum(np.asarray(most_kw, dtype=np.float64), lo)
    need = np.maximum(np.asarray(need_kwh, dtype=np.float64), 0.0)
    total = max(float(total_kw), 0.0)
    share = need_shares(shares, need, need_weight)
    if total <= lo.sum():  # out of reach below: every site takes its least anyway; ask for no more than the total
        return total * (lo / lo.sum() if lo.sum() > 0 else share)
    if total >= hi.sum():  # out of reach above: every site at its most, the references still sum to the total
        return total * (hi / hi.sum() if hi.sum() > 0 else share)
    out = np.clip(total * share, lo, hi)
    left = total - float(out.sum())
    if left > 0:  # more to place: by need, then (nobody needing) by room
        room = hi - out
        for weights in (need, room):
            left = _fill(out, room, weights, left, +1.0)
    elif left < 0:  # less: from those furthest above their least
        room = out - lo
        _fill(out, room, room, -left, -1.0)
    return out


def _fill(out: np.ndarray, room: np.ndarray, weights: np.ndarray, amount: float, sign: float) -> float:
    """Move `amount` into (sign +1) or out of (−1) `out` in proportion to `weights`, none beyond its `room`
    (water-filling; both updated in place); what could not be moved."""
    open_ = (room > 1e-12) & (weights > 0)
    while amount > 1e-9 and open_.any():
        w = np.where(open_, weights, 0.0)
        take = np.minimum(amount * (w / w.sum()), room)  # the shares first: subnormal weights times kW underflow
        moved = float(take.sum())
        if moved <= 0.0:  # nothing moves (every share rounds to 0): stop rather than spin
            break
        out += sign * take
        room -= take
        amount -= moved
        open_ &= room > 1e-12
    return amount


def fixed_shares(expected_kwh: np.ndarray) -> np.ndarray:
    """The independent alternative: each site follows a fixed share of the portfolio, its part of the energy."""
    e = np.asarray(expected_kwh, dtype=np.float64)
    return e / e.sum() if e.sum() > 0 else np.full(e.size, 1.0 / max(1, e.size))
