"""A sessions file's user ids are read as the wire's driver ids (`common.model.driver_ids`): ACN's digits as they
are, anything else as its stable hash, so a replay through the stations names its drivers as in process."""

from __future__ import annotations

from datetime import datetime

from common.model.driver_ids import driver_key
from common.model.sessions import read_sessions
from common.wire.messages import valid_id
from tests.sessions_data import LA, generate, with_users, write_csv, write_json


def test_user_ids_are_read_as_wire_driver_ids(tmp_path):
    sessions = with_users(generate(start=datetime(2020, 5, 4, tzinfo=LA), days=1, stations=3, seed=2))
    names = ["000000428", "Jane Doe", "DE*ABC*C123456*7", "x" * 200]
    sessions = [g if g.user is None else type(g)(**{**g.__dict__, "user": names[k % len(names)]})
                for k, g in enumerate(sessions)]
    for path in (write_csv(tmp_path / "s.csv.gz", sessions), write_json(tmp_path / "s.json", sessions)):
        got = {r.session_id: r.user_id for r in read_sessions(path).records}
        assert got == {g.session_id: driver_key(g.user) for g in sessions}, path
        assert all(u is None or valid_id(u) for u in got.values())
        assert "000000428" in got.values() and driver_key("Jane Doe") in got.values()
