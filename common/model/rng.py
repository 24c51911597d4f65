"""Named, seeded random streams: no global RNG anywhere in evfleet.

Every draw comes from `stream(seed, name, *keys)`, so a quantity depends only on the run's seed,
what it is, and its keys (a day index, say) — never on what else was drawn before it. Draws that
are made per EV use one call of size N, so EV i's values do not depend on the fleet size.
"""

from __future__ import annotations

import numpy as np

_STREAMS = {
    "ev_params": 1,
    "daily": 2,
    "weather": 3,
    "forecast": 4,
    "pv_noise": 5,
    "policy": 6,
    "initial": 7,
}


def stream(seed: int, name: str, *keys: int) -> np.random.Generator:
    """The generator of stream `name` under `seed`, specialised by integer `keys`."""
    try:
        sid = _STREAMS[name]
    except KeyError:
        raise ValueError(f"unknown random stream {name!r}") from None
    return np.random.default_rng([int(seed), sid, *(int(k) for k in keys)])
