"""The purchased curve as an input: curve files, the reference feed on the bus and its queryable, an
aggregator that joins late, and intraday updates (docs/gateways.md, "The purchased curve")."""

from __future__ import annotations

import json
import threading
import time
from datetime import datetime
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from common.control.reference import ReferenceCurve
from common.model.config import Config, ConfigError
from services.reference_feed.curve import CurveFeeder, load_curve

LA = ZoneInfo("America/Los_Angeles")
CAL = Config().time.calendar()


def _curve(feeder: CurveFeeder, now_s: float) -> ReferenceCurve:
    curve = ReferenceCurve(CAL.epoch_s, 600.0)
    for schedule in feeder.due(now_s):
        curve.put(*schedule)
    return curve


def test_a_dated_csv_in_local_time_and_epoch_seconds(tmp_path):
    f = tmp_path / "c.csv"
    f.write_text("time,kW\n2020-11-02T13:00:00,20\n2020-11-02T13:15:00,30\n2020-11-02T13:30:00,40\n")
    start = datetime(2020, 11, 2, 13, tzinfo=LA).timestamp()
    curve = load_curve(f, LA)
    assert curve.dated == [(start, 900.0, [20.0, 30.0, 40.0])] and curve.daily is None
    c = _curve(CurveFeeder(curve, CAL), start)
    k = round((start - CAL.epoch_s) / 600)
    assert c.steps(k, 5)[:4].tolist() == [20.0, 25.0, 30.0, 40.0] and np.isnan(c.steps(k, 5)[4])  # step means
    g = tmp_path / "e.json"
    g.write_text(json.dumps([{"start": start, "step_s": 3600, "values_kw": [5]}]))
    assert load_curve(g, LA).dated == [(start, 3600.0, [5.0])]


def test_a_daily_profile_is_bought_every_local_day_on_the_wall_clock(tmp_path):
    f = tmp_path / "d.csv"
    f.write_text("".join(f"{h:02d}:00,{10.0 * (h == 7)}\n" for h in range(24)))  # 10 kW from 07:00 to 08:00
    feeder = CurveFeeder(load_curve(f, LA), CAL)
    sunday = datetime(2020, 11, 1, 0, 30, tzinfo=LA).timestamp()  # the 25-hour day
    c = _curve(feeder, sunday)
    for day in (datetime(2020, 11, 1, 7, 0, tzinfo=LA), datetime(2020, 11, 2, 7, 0, tzinfo=LA)):
        k = round((day.timestamp() - CAL.epoch_s) / 600)
        assert c.steps(k - 1, 8).tolist() == [0.0] + [10.0] * 6 + [0.0]  # 07:00–08:00 local, both days
    assert feeder.due(sunday + 60) == []  # handed out once
    assert len(feeder.due(sunday + 86400 + 3600)) == 1  # the day after tomorrow, when tomorrow comes


@pytest.mark.parametrize(("text", "suffix", "needle"), [
    ("time,kW\n00:00,5\n", ".csv", "at least two rows"),
    ("00:00,5\n01:00,5\n03:00,5\n", ".csv", "row 3: rows must be evenly spaced"),
    ("00:00,5\n12:00,-1\n", ".csv", "not a power in kW"),
    ("01:00,5\n13:00,5\n", ".csv", "starts at 00:00"),
    ("00:00,5\n08:00,5\n", ".csv", "covers 24 h"),
    ("tomorrow,5\nlater,5\n", ".csv", "neither epoch seconds nor an ISO 8601 time"),
    ('{"start": 0, "values_kw": [1]}', ".json", "expected the keys start, step_s, values_kw"),
    ('{"start": 0, "step_s": 0, "values_kw": [1]}', ".json", "step_s"),
    ("{", ".json", "invalid JSON"),
    ("a", ".txt", "must end in .csv or .json"),
])
def test_a_bad_curve_file_is_one_line_naming_what_is_wrong(tmp_path, text, suffix, needle):
    f = tmp_path / f"bad{suffix}"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_curve(f, LA)
    assert needle in str(exc.value) and "\n" not in str(exc.value)


def test_the_cli_refuses_a_bad_curve_before_joining_the_bus(tmp_path):
    import subprocess
    import sys

    f = tmp_path / "bad.csv"
    f.write_text("00:00,5\n")
    for args in (["reference-feed", "--file", str(f)], ["aggregator", "--live", "--policy", "greedy", "--reference",
                                                        str(f)]):
        r = subprocess.run([sys.executable, "-m", "services", *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "at least two rows" in r.stderr, r.stderr


@pytest.mark.slow
def test_the_feed_serves_a_late_aggregator_and_publishes_an_update(tmp_path):
    """Three schedules in force (a dated one and two days of a profile) reach an aggregator that asks after
    they were published; an edit of the file is published again and replaces the curve where it covers it."""
    from common.control.registry import make_policy
    from common.model.config import Case
    from common.wire.bus import BusConfig, Inbox, Keys, free_port, open_session, router_config, subscribe
    from common.wire.messages import ReferenceSchedule
    from services.aggregator.core import AggregatorCore
    from services.aggregator.service import query_references
    from services.reference_feed.service import FeedOptions, run_reference_feed

    f = tmp_path / "c.json"
    now = time.time()
    f.write_text(json.dumps([{"start": now - 600, "step_s": 600, "values_kw": [1.0] * 6},
                             {"daily": {"step_min": 60, "values_kw": [3.0] * 24}}]))
    ep = f"tcp/127.0.0.1:{free_port()}"
    bus = BusConfig(connect=(ep,), site="ref")
    stop = threading.Event()
    published: list[int] = []
    with open_session(router_config(ep)):
        feed = threading.Thread(target=run_reference_feed, args=(Config(), bus, FeedOptions(
            file=f, check_s=0.2, stop=stop)), kwargs={"on_publish": published.append}, daemon=True)
        feed.start()
        try:
            deadline = time.monotonic() + 20
            while not published and time.monotonic() < deadline:
                time.sleep(0.05)
            with open_session(bus) as session:
                core = AggregatorCore(Config(), Case.load, make_policy("greedy"))
                inbox = Inbox("t", rejected=core.rejected)
                got: list = []
                subscribe(session, Keys("ref").reference, inbox, ReferenceSchedule, "reference")
                assert query_references(session, Keys("ref"), inbox, core) == 3
                k = int(np.ceil((now - 600 - CAL.epoch_s) / 600))  # the first step the dated schedule covers whole
                assert core.reference.steps(k, 1)[0] == 1.0 and core.reference.steps(k + 10, 1)[0] == 3.0
                f.write_text(json.dumps([{"start": now - 600, "step_s": 600, "values_kw": [2.0] * 6}]))
                while time.monotonic() < deadline and not got:
                    try:
                        got.append(inbox.get(timeout=0.5))
                    except Exception:  # queue.Empty: the feed has not seen the edit yet
                        continue
                core.on_reference(got[0][2])
                assert core.reference.steps(k, 1)[0] == 2.0 and core.reference.steps(k + 10, 1)[0] == 3.0
        finally:
            stop.set()
            feed.join(10)
    assert not feed.is_alive()
