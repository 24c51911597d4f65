"""Admission of received messages (common.wire.guard, common.wire.bus.Inbox): order, floods, counts, bounded logs."""

from __future__ import annotations

import threading

import msgpack
from hypothesis import given, settings
from hypothesis import strategies as st

from common.wire.bus import Inbox
from common.wire.guard import RateLimitedLog, Rejections, SourceGuard
from common.wire.messages import EVStatus, encode

KEY = "evfleet/t/ev/ev-1/status"


def _status(seq: int, t: float, **kw) -> EVStatus:
    fields = dict(seq=seq, time=t, ev_id="ev-1", station_id="s", plugged=True, departure=t + 3600,
                  energy_needed_kwh=5.0, energy_to_full_kwh=8.0, power_kw=0.0, max_power_kw=7.0)
    return EVStatus(**(fields | kw))


def test_order_rejects_duplicates_and_late_messages_but_accepts_a_restarted_publisher():
    g = SourceGuard()
    assert g.order(KEY, 5, 100.0) is None
    assert g.order(KEY, 5, 100.0) == "duplicate"
    assert g.order(KEY, 4, 100.0) == "out_of_order"
    assert g.order(KEY, 3, 40.0) == "out_of_order"
    assert g.order("other/key", 0, 0.0) is None  # per source
    assert g.order(KEY, 0, 160.0) is None and g.restarts == 1  # counts from 0 again, later time
    assert g.order(KEY, 1, 160.0) is None


def test_a_forged_future_message_cannot_lock_a_key():
    g = SourceGuard(horizon_s=3600)
    g.now = 1000.0
    assert g.order(KEY, 2**63 - 1, 9e10) == "future"  # rejected, and not remembered
    assert g.order(KEY, 0, 1000.0 + 3600) is None
    assert g.order(KEY, 1, 5200.0) is None  # the legitimate source goes on
    for i in range(2, 30):  # a consumer whose clock lags behind its queue: the source's own stamps count
        assert g.order(KEY, i, 5200.0 + 600 * i) is None
    assert g.order("fresh/key", 0, 9e10) == "future"  # a new source: judged by the loop's clock


def test_floods_are_capped_per_source_and_window():
    g = SourceGuard(flood_limit=3, raw_limit=5)
    assert [g.count_valid(KEY) for _ in range(4)] == [True, True, True, False]
    assert g.count_valid("other") is True
    assert [g.count(KEY) for _ in range(6)] == [True] * 5 + [False]
    g.new_window()
    assert g.count_valid(KEY) and g.count(KEY)


def test_inbox_counts_every_reason_and_passes_only_valid_new_messages():
    lines: list[str] = []
    inbox = Inbox("t", log=RateLimitedLog("t", write=lines.append))
    inbox.guard.flood_limit = 3
    assert inbox.admit(KEY, b"\xc1garbage", EVStatus) is None
    assert inbox.admit(KEY, msgpack.packb([1, 2]), EVStatus) is None
    assert inbox.admit(KEY, msgpack.packb({"v": 2, "seq": 0, "time": 0}), EVStatus) is None
    bad_soc = msgpack.packb(_status(0, 600.0).model_dump() | {"soc": 1.5})
    assert inbox.admit(KEY, bad_soc, EVStatus) is None
    ok = encode(_status(1, 600.0))
    assert inbox.admit(KEY, ok, EVStatus) == _status(1, 600.0)
    assert inbox.admit(KEY, ok, EVStatus) is None  # the same bytes again
    assert inbox.admit(KEY, encode(_status(0, 600.0)), EVStatus) is None
    for seq in (2, 3, 4):
        inbox.admit(KEY, encode(_status(seq, 600.0 + seq)), EVStatus)
    got = inbox.rejected.snapshot()
    assert got.pop("not_msgpack") == 1 and got.pop("not_a_map") == 1 and got.pop("version") == 1
    assert got.pop("duplicate") == 1 and got.pop("out_of_order") == 1 and got.pop("flood") == 1
    assert sum(got.values()) == 1  # the SOC of 1.5, under the codec's reason for it
    assert inbox.accepted == 3
    assert len(lines) == sum(inbox.rejected.snapshot().values())  # one per reason: all different so far


def test_the_subscriptions_copy_of_a_recovered_status_is_not_a_rejection_but_a_second_one_is():
    # The aggregator asked the stations for a status (recover_statuses) and applied the reply; the same status
    # then comes on the subscription, late on a loaded machine: one message, not a duplicate to count.
    inbox = Inbox("t")
    status = _status(4, 600.0)
    assert inbox.guard.order(KEY, status.seq, status.time) is None  # the reply, applied
    inbox.recovered(KEY, status.seq)
    assert inbox.admit(KEY, encode(status), EVStatus) is None  # its copy: dropped, uncounted
    assert inbox.rejected.snapshot().get("duplicate", 0) == 0
    assert inbox.admit(KEY, encode(status), EVStatus) is None  # once more: that is a duplicate
    assert inbox.rejected.snapshot()["duplicate"] == 1
    other = "evfleet/s/ev/ev-2/status"
    assert inbox.guard.order(other, 7, 600.0) is None
    inbox.recovered(other, 7)
    assert inbox.admit(other, encode(_status(6, 590.0, ev_id="ev-2")), EVStatus) is None  # older: still counted
    assert inbox.rejected.snapshot()["out_of_order"] == 1


def test_rejection_log_is_bounded_per_reason_and_counts_what_it_skipped():
    now = [0.0]
    lines: list[str] = []
    log = RateLimitedLog("agg", interval_s=10.0, write=lines.append, clock=lambda: now[0])
    for i in range(10_000):
        now[0] = i * 0.001  # 10,000 garbage messages in 10 s
        log("not_msgpack", KEY, "bad")
    log("version", KEY, "v 2")
    assert len(lines) == 2  # the first garbage, the first version error
    now[0] = 10.5
    log("not_msgpack", KEY, "bad")
    assert len(lines) == 3 and "rejected 10000 message(s) (not_msgpack)" in lines[-1]


def test_rejections_count_exactly_from_many_threads():
    r = Rejections()

    def work() -> None:
        for _ in range(20_000):
            r.add("flood")

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert r.snapshot() == {"flood": 80_000}


def test_a_stamp_ahead_of_the_clock_cannot_lock_a_key_and_one_beyond_the_skew_is_future():
    """The tolerated skew is a setting (`site.clock_skew_s`, default two control steps). Within it, a forged
    seq 2⁶³−1 stamped 10 min ahead is accepted but not trusted as the bar: the good messages go on."""
    from common.model.config import Config

    assert Config().clock_skew_s() == 2400.0
    assert Config.model_validate({"site": {"clock_skew_s": 90}}).clock_skew_s() == 90.0
    inbox = Inbox("t", skew_s=Config().clock_skew_s())
    g = inbox.guard
    g.now = 1000.0
    assert g.order(KEY, 5, 1000.0) is None
    assert g.order(KEY, 2**63 - 1, 1600.0) is None  # 10 min ahead: within the skew
    for seq, t in ((6, 1010.0), (7, 1020.0)):  # the clock moves on with the good messages
        g.now = t
        assert g.order(KEY, seq, t) is None
    assert g.order(KEY, 7, 1020.0) == "duplicate" and g.order(KEY, 6, 1010.0) == "out_of_order"
    assert g.order(KEY, 8, 1020.0 + 2401.0) == "future"
    assert Inbox("t", skew_s=90.0).guard.horizon_s == 90.0


def test_lockstep_stamps_a_step_ahead_keep_the_order_check_strict():
    """Sim mode: a step's messages are stamped one step after the last tick served (`lead_s`), so an older `seq`
    at that same stamp (a sprayed replay) is still out of order."""
    inbox = Inbox("t", step_s=600.0)
    g = inbox.guard
    g.now = 1000.0
    assert g.order(KEY, 5, 1600.0) is None
    assert g.order(KEY, 4, 1600.0) == "out_of_order" and g.order(KEY, 5, 1600.0) == "duplicate"
    assert g.order(KEY, 0, 2200.0) is None and g.restarts == 1  # a restarted simulator, a step later


@settings(deadline=None, max_examples=300, derandomize=True)
@given(now=st.none() | st.sampled_from([0.0, 600.0, 1200.0]),
       rounds=st.lists(st.lists(st.tuples(st.sampled_from(["a", "b", "c"]), st.integers(0, 6),
                                          st.sampled_from([0.0, -0.0, 600.0, 1200.0, 1800.0, 4000.0, 9000.0])),
                                max_size=8), max_size=4))
def test_a_drain_admitted_at_once_is_admitted_as_one_by_one(now, rounds) -> None:
    """`SourceGuard.admit_many` (a drain's rows) = `order` then `count_valid` of each, in order, state and all."""
    one, many = SourceGuard(flood_limit=3, lead_s=600.0), SourceGuard(flood_limit=3, lead_s=600.0)
    for r, batch in enumerate(rounds):
        for g in (one, many):
            g.now = None if now is None else now + 600.0 * r
            g.new_window()
        expected = []
        for source, seq, t in batch:
            reason = one.order(source, seq, t)
            expected.append(reason if reason is not None or one.count_valid(source) else "flood")
        got = many.admit_many([b[0] for b in batch], [b[1] for b in batch], [b[2] for b in batch])
        assert got == expected
        assert many._last == one._last and many._valid == one._valid and many.restarts == one.restarts
