"""The charge commands a decision makes, in the form the bus carries them to each EV's sender.

An EV whose statuses come in a gateway's columnar batches (`EVStatusColumns`) gets its command in that gateway's
`ChargeCommandColumns`; every other EV gets a `ChargeCommand` of its own (`Command`, with the gateway of its
statuses or None for a station: `services.aggregator.service` publishes them).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from common.control.controller import Commands
from common.wire.columns import f64_bytes, u8_bytes
from services.aggregator.intake import StatusIntake


class Command(NamedTuple):
    """A `ChargeCommand`'s fields, built from validated state (the hot path: no model per EV)."""

    v: int
    seq: int
    time: float
    ev_id: str
    power_kw: float
    forced: bool
    valid_until: float


def command_messages(commands: Commands, slots: np.ndarray, intake: StatusIntake, now: float, until: float,
                     seq: int) -> tuple[list[tuple[str | None, Command]], list[dict], int]:
    """The commands of the EVs in `slots`, valid until `until`, numbered on from `seq`.

    Returns the per-EV commands as (gateway or None, command), the `ChargeCommandColumns` field maps (one per
    columnar gateway, numbered first, in gateway order) and the last sequence number used.
    """
    on, forced, kw = commands.on, commands.forced, commands.power_kw
    columns = []
    codes = intake.col_gw[slots]
    columnar = codes >= 0
    if columnar.any():
        for code in np.unique(codes[columnar]).tolist():
            sel = slots[codes == code]
            seq += 1
            columns.append({
                "v": 1, "seq": seq, "time": now, "gateway_id": intake.col_names[code],
                "ev_id": [intake.ids[s] for s in sel.tolist()],
                "power_kw": f64_bytes(np.where(on[sel], kw[sel], 0.0)), "forced": u8_bytes(forced[sel]),
                "valid_until": f64_bytes(np.full(sel.size, until)),
            })
        slots = slots[~columnar]
    ids, gateway = intake.ids, intake.gateway
    out = []
    for s, is_on, is_forced, p in zip(slots.tolist(), on[slots].tolist(), forced[slots].tolist(),
                                     kw[slots].tolist(), strict=True):
        seq += 1
        out.append((gateway[s], Command(1, seq, now, ids[s], p if is_on else 0.0, is_forced, until)))
    return out, columns, seq
