"""The inbox's zenoh channels (`subscribe(..., bulk=True)`, common/wire/bus.py): what waits in them is admitted by
the loop before what the callbacks queued, a drain of several statuses comes as rows, and an idle channel does not
keep the loop waking every 2 ms (`BULK_QUIET_S`)."""

from __future__ import annotations

import queue
from dataclasses import dataclass

import pytest

from common.wire.bus import BULK_QUIET_S, ROWS, Inbox
from common.wire.messages import EVStatus, Tick, encode, pack
from tests.wire.test_status_rows import B, _status


@dataclass
class _Payload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@dataclass
class _Sample:
    key_expr: str
    payload: _Payload


class _Channel:
    """A zenoh channel handler's `try_recv`, fed by the test; counts how often the loop looked."""

    def __init__(self) -> None:
        self.waiting: list[_Sample] = []
        self.looks = 0

    def send(self, key: str, data: bytes) -> None:
        self.waiting.append(_Sample(key, _Payload(data)))

    def try_recv(self) -> _Sample | None:
        self.looks += 1
        return self.waiting.pop(0) if self.waiting else None


def _inbox() -> tuple[Inbox, _Channel]:
    inbox, channel = Inbox("t", step_s=600.0), _Channel()
    inbox.add_channel(channel, EVStatus, "status")  # type: ignore[arg-type]
    return inbox, channel


def test_a_steps_statuses_come_as_rows_before_the_tick_queued_after_them() -> None:
    inbox, channel = _inbox()
    for i in range(3):
        channel.send(f"{B}/ev/ev-{i}/status", pack(_status(f"ev-{i}", i)))
    inbox.q.put(("tick", f"{B}/clock", Tick(seq=1, time=600.0, step=1, statuses=3)))
    tag, _, rows = inbox.get(timeout=1.0)
    assert tag == "status" + ROWS and list(rows.ev_id) == ["ev-0", "ev-1", "ev-2"]  # type: ignore[attr-defined]
    assert inbox.get(timeout=1.0)[0] == "tick"
    channel.send(f"{B}/ev/ev-7/status", pack(_status("ev-7", 7)))  # alone: the message itself
    tag, key, msg = inbox.get(timeout=1.0)
    assert (tag, key) == ("status", f"{B}/ev/ev-7/status") and isinstance(msg, EVStatus)
    assert inbox.accepted == 4


def test_a_rejected_status_in_a_channel_is_counted_and_the_rest_still_come() -> None:
    inbox, channel = _inbox()
    channel.send(f"{B}/ev/ev-0/status", b"\xc1")
    channel.send(f"{B}/ev/ev-1/status", encode(EVStatus(**_status("ev-1", 1))))
    tag, key, _ = inbox.get(timeout=1.0)
    assert (tag, key) == ("status", f"{B}/ev/ev-1/status")
    assert sum(inbox.rejected.snapshot().values()) == 1
    with pytest.raises(queue.Empty):
        inbox.get_nowait()


def test_an_idle_channel_is_looked_at_rarely_and_often_again_once_it_carries_traffic() -> None:
    inbox, channel = _inbox()
    with pytest.raises(queue.Empty):
        inbox.get(timeout=0.5)
    # Every 2 ms that would be ~250 looks; every 50 ms once quiet it is ~10. A busy machine only lowers it.
    assert channel.looks < 50
    channel.send(f"{B}/ev/ev-0/status", pack(_status("ev-0", 0)))
    assert inbox.get(timeout=1.0)[0] == "status"
    looks = channel.looks
    with pytest.raises(queue.Empty):
        inbox.get(timeout=0.2)  # within the quiet second after traffic: every 2 ms again
    assert channel.looks - looks > 10  # ~100 at 2 ms, ~4 at 50 ms
    assert BULK_QUIET_S > 0.2
