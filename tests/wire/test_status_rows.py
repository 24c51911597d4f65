"""Per-EV statuses admitted together as columns (`common.wire.fast.status_rows`, `Inbox.admit_rows`) hold to what
one-by-one decoding with the strict model does: the fast path only accepts what the model accepts, with the same
values, and an inbox counts the same accepted and rejected messages either way (common/wire/bus.py)."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from common.wire import fast
from common.wire.bus import ROWS, Inbox
from common.wire.messages import ChargeCommand, EVStatus, MessageError, decode, encode, pack
from common.wire.rows import CommandRows, StatusRows
from tests.wire.test_codec_fuzz import FUZZ, _scalars, charge_commands, ev_statuses

FIELDS = list(EVStatus.model_fields)
NUMS = ["time", "departure", "energy_needed_kwh", "energy_to_full_kwh", "power_kw", "max_power_kw",
        "min_power_kw", "soc"]
B = "evfleet/t"


def status_rows(keys: list[str], raws: list[dict]) -> StatusRows | None:
    """`fast.status_rows` of these field maps as their payloads."""
    return fast.status_rows(keys, [msgpack.packb(r, use_bin_type=True) for r in raws])


def command_rows(keys: list[str], raws: list[dict]) -> CommandRows | None:
    return fast.command_rows(keys, [msgpack.packb(r, use_bin_type=True) for r in raws])


def _model(raw: dict, model: type = EVStatus) -> EVStatus | None:
    try:
        return decode(msgpack.packb(raw, use_bin_type=True), model)
    except MessageError:
        return None


def _row(rows: StatusRows, i: int) -> dict[str, Any]:
    out: dict[str, Any] = {"ev_id": rows.ev_id[i], "station_id": rows.station_id[i], "seq": rows.seq[i],
                           "plugged": bool(rows.plugged[i]), "modulating": bool(rows.modulating[i])}
    for name in NUMS:
        x = float(getattr(rows, name)[i])
        out[name] = None if math.isnan(x) else x
    return out


def _same(rows: StatusRows, i: int, msg: EVStatus) -> bool:
    return _row(rows, i) == {k: getattr(msg, k) for k in _row(rows, i)}


def _raw(msg: EVStatus) -> dict:
    return msgpack.unpackb(encode(msg))


@FUZZ
@given(msgs=st.lists(ev_statuses(), min_size=1, max_size=6))
def test_valid_statuses_take_the_fast_path_with_the_models_values(msgs: list[EVStatus]) -> None:
    rows = status_rows([""] * len(msgs), [_raw(m) for m in msgs])
    assert rows is not None  # valid: the fast path, or it would never be used
    for i, m in enumerate(msgs):
        assert _same(rows, i, m)


@FUZZ
@given(msg=ev_statuses(), data=st.data())
def test_a_field_set_to_anything_is_accepted_only_where_the_model_accepts_it(msg: EVStatus,
                                                                              data: st.DataObject) -> None:
    raw = _raw(msg)
    name = data.draw(st.sampled_from(FIELDS))
    raw[name] = data.draw(_scalars | st.floats(min_value=-1, max_value=2) | st.integers(-3, 3))
    rows = status_rows([""], [raw])
    model = _model(raw)
    if rows is not None:  # accepted here: the model accepts it too, with the same values
        assert model is not None, (name, raw[name])
        assert _same(rows, 0, model)
    else:  # and what the model takes, the fast path takes too (or it would seldom run)
        assert model is None, (name, raw[name])


@FUZZ
@given(msg=ev_statuses(), data=st.data())
def test_a_missing_or_unknown_key_is_a_row_exactly_where_the_model_takes_it(msg: EVStatus,
                                                                           data: st.DataObject) -> None:
    raw = _raw(msg)
    if data.draw(st.booleans()):  # a required key (refused), or an optional one (its default, in both)
        del raw[data.draw(st.sampled_from(FIELDS))]
    else:
        raw[data.draw(st.text(min_size=1, max_size=8).filter(lambda k: k not in FIELDS))] = 1
    rows, model = status_rows([""], [raw]), _model(raw)
    assert (rows is None) == (model is None), raw
    if rows is not None:
        assert _same(rows, 0, model)


def test_integers_for_numbers_are_taken_as_the_model_takes_them() -> None:
    raw = {"v": 1, "seq": 3, "time": 600, "ev_id": "ev-1", "station_id": "wb-1", "plugged": True, "departure": 4200,
           "energy_needed_kwh": 2, "energy_to_full_kwh": 10, "power_kw": 0, "max_power_kw": 11, "min_power_kw": 0,
           "modulating": False, "soc": 0}
    rows = status_rows([""], [raw])
    assert rows is not None and _same(rows, 0, _model(raw))


def test_the_models_own_checks_hold_per_row() -> None:
    good = {"v": 1, "seq": 0, "time": 600.0, "ev_id": "ev-1", "station_id": "wb-1", "plugged": True,
            "departure": None, "energy_needed_kwh": 5.0, "energy_to_full_kwh": 10.0, "power_kw": 0.0,
            "max_power_kw": 11.0, "min_power_kw": 0.0, "modulating": False, "soc": None}
    assert status_rows(["", ""], [good, dict(good, ev_id="ev-2")]) is not None
    for bad in ({"energy_needed_kwh": 10.5}, {"min_power_kw": 12.0}, {"soc": 1.5}, {"soc": float("nan")},
                {"time": float("inf")}, {"ev_id": "a/b"}, {"plugged": 1}, {"seq": -1}, {"seq": True}, {"v": 2},
                {"station_id": "x\n"}, {"departure": -1.0}, {"power_kw": 1e5}):
        assert _model(dict(good, **bad)) is None, bad  # the model refuses each ...
        assert status_rows(["", ""], [good, dict(good, **bad)]) is None, bad  # ... and so does the batch
    # Unplugged: the need is what the stay lacked, no check against the battery (as the model).
    assert status_rows([""], [dict(good, plugged=False, energy_needed_kwh=10.5)]) is not None


# -- the inbox: the same counts and messages either way ---------------------------------------------------------


def _status(ev: str, seq: int, t: float = 600.0, **kw: Any) -> dict:
    return {"v": 1, "seq": seq, "time": t, "ev_id": ev, "station_id": "wb-" + ev, "plugged": True,
            "departure": 9000.0, "energy_needed_kwh": 5.0, "energy_to_full_kwh": 10.0, "power_kw": 0.0,
            "max_power_kw": 11.0, "min_power_kw": 0.0, "modulating": False, "soc": 0.5, **kw}


def _one_by_one(items: list[tuple[str, bytes]]) -> tuple[Inbox, list[tuple[str, EVStatus]]]:
    inbox = Inbox("t", step_s=600.0)
    out = []
    for key, data in items:
        msg = inbox.admit(key, data, EVStatus)
        if msg is not None:
            out.append((key, msg))
    return inbox, out


def _together(items: list[tuple[str, bytes]]) -> tuple[Inbox, list[tuple[str, dict]], int]:
    """Admitted as one drain; (inbox, (key, fields) in order, how many came as rows)."""
    inbox = Inbox("t", step_s=600.0)
    inbox.admit_rows([k for k, _ in items], [d for _, d in items], "status", EVStatus)
    out, n_rows = [], 0
    for tag, key, msg in inbox._ready:
        if tag == "status" + ROWS:
            n_rows += len(msg)
            out += [(msg.keys[i], _row(msg, i)) for i in range(len(msg))]
        else:
            out.append((key, {k: getattr(msg, k) for k in _row_keys()}))
    return inbox, out, n_rows


def _row_keys() -> list[str]:
    return ["ev_id", "station_id", "seq", "plugged", "modulating", *NUMS]


def _check_same(items: list[tuple[str, bytes]]) -> int:
    a, one = _one_by_one(items)
    b, together, n_rows = _together(items)
    assert a.accepted == b.accepted
    assert a.rejected.snapshot() == b.rejected.snapshot()
    assert [(k, {f: getattr(m, f) for f in _row_keys()}) for k, m in one] == together
    return n_rows


def test_a_clean_step_comes_as_rows_and_duplicates_replays_and_the_future_are_counted_alike() -> None:
    items = [(f"{B}/ev/ev-{i}/status", pack(_status(f"ev-{i}", 10 + i))) for i in range(5)]
    assert _check_same(items) == 5
    replay = [*items, items[1], (items[2][0], pack(_status("ev-2", 5)))]  # a duplicate, an older seq
    assert _check_same(replay) == 5
    future = [*items, (f"{B}/ev/ev-9/status", pack(_status("ev-9", 1, t=600.0 + 86400)))]
    _check_same(future)


def test_one_bad_message_sends_the_drain_one_by_one_with_the_same_counts() -> None:
    items = [(f"{B}/ev/ev-{i}/status", pack(_status(f"ev-{i}", i))) for i in range(4)]
    for bad in (b"\xc1", pack({"v": 1}), pack(_status("ev-x", 1, soc=2.0)), pack([1, 2]),
                pack(_status("ev-y", 1, extra=1))):
        assert _check_same([*items[:2], (f"{B}/ev/ev-x/status", bad), *items[2:]]) == 0


def test_a_flood_is_counted_alike() -> None:
    inbox_cap = Inbox("t").guard.raw_limit
    key = f"{B}/ev/ev-1/status"
    items = [(key, pack(_status("ev-1", i))) for i in range(inbox_cap + 3)]
    _check_same(items)


# -- the aggregator: rows fold into the view as the messages would ----------------------------------------------


def _core():
    from common.control.registry import make_policy
    from common.model.config import Case, Config
    from services.aggregator.core import AggregatorCore

    return AggregatorCore(Config(seed=1).with_fleet_size(8), Case.load, make_policy("greedy"))


def _view(core) -> dict[str, np.ndarray]:
    core._apply_pending()
    v = core.view
    n = len(core.intake.ids)
    order = np.argsort(np.array(core.intake.ids))
    return {"ids": np.array(core.intake.ids)[order], "plugged": v.plugged[:n][order],
            "needed": v.energy_needed_kwh[:n][order], "power": core.power[:n][order],
            "source": np.array(core.intake.source)[order]}


def test_rows_fold_into_the_view_as_the_messages_do() -> None:
    from services.aggregator.service import take_statuses

    steps = [_status("ev-1", 1), _status("ev-2", 2, plugged=False), _status("ev-1", 3, energy_needed_kwh=4.0),
             _status("ev-3", 4, power_kw=11.0)]
    late = _status("ev-2", 5, energy_needed_kwh=1.0)  # after the rows: a message of its own wins
    early = _status("ev-3", 0, energy_needed_kwh=9.0)  # before the rows: the row wins
    one, rows = _core(), _core()
    for s in [early, *steps, late]:
        take_statuses(one, "status", f"{B}/ev/{s['ev_id']}/status", EVStatus(**s))
    take_statuses(rows, "status", f"{B}/ev/ev-3/status", EVStatus(**early))
    batch = status_rows([f"{B}/ev/{s['ev_id']}/status" for s in steps], steps)
    assert batch is not None
    counted = take_statuses(rows, "status" + ROWS, "", batch)
    assert counted == {600.0: 4}
    take_statuses(rows, "status", f"{B}/ev/ev-2/status", EVStatus(**late))
    a, b = _view(one), _view(rows)
    for k in a:
        assert (a[k] == b[k]).all(), k
    assert b["needed"].tolist() == [4.0, 1.0, 5.0]  # ev-1's later row, ev-2's late message, ev-3's row


def test_a_row_under_another_evs_key_is_rejected_and_not_counted() -> None:
    from services.aggregator.service import take_statuses

    core = _core()
    batch = status_rows([f"{B}/ev/ev-1/status", f"{B}/ev/ev-1/status"], [_status("ev-1", 1), _status("ev-2", 2)])
    assert take_statuses(core, "status" + ROWS, "", batch) == {600.0: 1}
    assert core.rejected.snapshot() == {"key_mismatch": 1}
    assert _view(core)["ids"].tolist() == ["ev-1"]


def test_a_dead_stations_pending_rows_are_dropped() -> None:
    core = _core()
    batch = status_rows([f"{B}/ev/ev-{i}/status" for i in (1, 2)], [_status("ev-1", 1), _status("ev-2", 2)])
    core.on_status_rows(batch)
    core.drop_sources({"wb-ev-1"})
    core._apply_pending()
    assert core.view.plugged[core.intake.slot_of["ev-2"]] and not core.view.plugged[core.intake.slot_of["ev-1"]]


# -- commands: the same for `ChargeCommand` and the stations -------------------------------------------------------

CMD_FIELDS = list(ChargeCommand.model_fields)


def _cmd_row(rows: CommandRows, i: int) -> dict[str, Any]:
    return {"ev_id": rows.ev_id[i], "seq": rows.seq[i], "time": float(rows.time[i]),
            "power_kw": float(rows.power_kw[i]), "forced": bool(rows.forced[i]),
            "valid_until": float(rows.valid_until[i])}


@FUZZ
@given(msg=charge_commands(), data=st.data())
def test_a_command_with_a_field_set_to_anything_is_a_row_exactly_where_the_model_accepts_it(
        msg: ChargeCommand, data: st.DataObject) -> None:
    raw = msgpack.unpackb(encode(msg))
    if data.draw(st.booleans()):
        name = data.draw(st.sampled_from(CMD_FIELDS))
        raw[name] = data.draw(_scalars | st.floats(min_value=-1, max_value=2) | st.integers(-3, 3))
    rows = command_rows([""], [raw])
    model = _model(raw, ChargeCommand)
    assert (rows is None) == (model is None), raw
    if rows is not None:
        assert _cmd_row(rows, 0) == {k: getattr(model, k) for k in _cmd_row(rows, 0)}


def test_stations_apply_command_rows_as_they_apply_the_messages() -> None:
    from common.model.config import Config
    from services.charger_sim.service import Stations, _apply

    one, rows = Stations(Config(seed=1).with_fleet_size(4)), Stations(Config(seed=1).with_fleet_size(4))
    a, b, c = one.ids[:3]
    cmds = [{"v": 1, "seq": i, "time": 600.0, "ev_id": ev, "power_kw": kw, "forced": False, "valid_until": 1800.0}
            for i, (ev, kw) in enumerate([(a, 7.0), (b, 0.0), (a, 0.0), ("ev-x", 3.0), (c, 11.0)])]
    keys = [f"{B}/ev/{c['ev_id']}/cmd" for c in cmds]
    keys[4] = f"{B}/ev/{b}/cmd"  # c's command under b's key: forged
    n_one = sum(_apply(one, "cmd", k, ChargeCommand(**c)) for k, c in zip(keys, cmds, strict=True))
    batch = command_rows(keys, cmds)
    assert batch is not None
    assert _apply(rows, "cmd" + ROWS, "", batch) == n_one == 4
    for name in ("cmd_on", "cmd_kw", "cmd_until"):
        assert (getattr(one, name) == getattr(rows, name)).all(), name
    assert one.rejected.snapshot() == rows.rejected.snapshot() == {"key_mismatch": 1, "unknown_ev": 1}
    assert not rows.cmd_on[rows.index[a]]  # its later command (0 kW) won
