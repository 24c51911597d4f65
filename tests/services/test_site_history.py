"""The site's own history (services/aggregator/history.py) and its learning loop (autonomy.py), without a bus:
what the live path records is what the site lived, the file survives kill -9, nights fall on local midnights
(DST too), exploration stays in its window, and the export reads back as the same sessions."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from common.control.registry import make_policy
from common.learn.experience import Observed
from common.learn.fqi import FittedQIteration
from common.model.acn import write_sessions
from common.model.config import Case, parse_config
from common.model.rewards import reward
from common.model.sessions import build_replay, read_sessions, resolve_sessions
from common.sim.simulator import FleetSim, control_steps
from common.wire.messages import EVStatus
from services.aggregator.autonomy import SiteLearning, SiteLog, SitePolicy
from services.aggregator.core import AggregatorCore
from services.aggregator.history import (
    SCHEMA_VERSION,
    HistoryError,
    SiteRecorder,
    closed_stays,
    connect,
    session_records,
    write_meta,
)
from tests.services.site_harness import column, run_site, sessions_config

LEARNER = dict(n_estimators=4, n_iterations=4, n_jobs=1)


class Nights(SiteLearning):
    """The learning loop with its nightly process replaced by a note of when it would start (and for which day)."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.spawned: list[tuple[int, float]] = []

    def _spawn(self, day: int) -> None:
        self.spawned.append((day, self.now_s(self.core)))


def _learning(tmp_path, cfg, explore: float = 0.0, cls=Nights, **kw) -> SiteLearning:
    return cls(tmp_path / "site.sqlite", "t", cfg, Case.load, FittedQIteration(**LEARNER), explore=explore,
               log=lambda m: None, **kw)


def test_the_live_path_records_the_transitions_and_stays_an_in_process_run_lives(tmp_path):
    """Greedy on the site's clock, statuses and commands as `run_live` takes them: every control step's
    transition is the simulator's (state, action, reward) bit for bit, and the stays are the replay's."""
    cfg = sessions_config()
    site = _learning(tmp_path, cfg)
    st, _ = run_site(cfg, Case.load, 1, site, site.policy)
    sim = FleetSim(cfg, Case.load)
    greedy = make_policy("greedy")
    greedy.reset(cfg, Case.load)
    dec = sim.reset()
    states, actions, rewards = [], [], []
    for _ in range(control_steps(cfg, 1)):
        states.append(Observed.of(dec, site.features).state)
        actions.append(greedy.act(dec))
        dec, r, _ = sim.step(actions[-1])
        rewards.append(r)
    db = site.db
    n = int(db.execute("SELECT COUNT(*) FROM transitions").fetchone()[0])
    assert n == control_steps(cfg, 1) - 1  # the day's last step has no successor yet
    assert column(db, "SELECT action FROM transitions ORDER BY day, step").tolist() == actions[:n]
    assert column(db, "SELECT reward FROM transitions ORDER BY day, step").tolist() == rewards[:n]
    got = np.array([np.frombuffer(r[0]) for r in db.execute("SELECT state FROM transitions ORDER BY day, step")])
    assert np.array_equal(got, np.array(states[:n]))
    # The stays, as the stations reported them: the sessions that left that day, their energy as delivered.
    stays = closed_stays(db)
    r, cal = build_replay(cfg), cfg.time.calendar()
    left = np.flatnonzero(r.depart_min < cal.day_start_min(1))
    assert len(stays) == left.size == sim.days[0].departures
    by_key = {(s.station_id, s.plugged_s): s for s in stays}
    for i in left.tolist():
        s = by_key[(r.stations[r.slot[i]], cal.epoch_s + 60.0 * r.arrive_min[i])]
        assert s.unplugged_s == cal.epoch_s + 60.0 * r.depart_min[i]
        assert s.declared_s == cal.epoch_s + 60.0 * r.declared_min[i]
        assert s.requested_kwh == pytest.approx(r.request_kwh[i], abs=1e-9)
        assert s.delivered_kwh == pytest.approx(st.fleet.delivered_kwh[i], abs=1e-9)
    assert sum(s.outcome == "deadline_miss" for s in stays) == sim.days[0].deadline_misses
    site.close()


@pytest.mark.parametrize("fmt", ["acn-csv", "acn-json"])
def test_the_export_reads_back_as_the_same_sessions(tmp_path, fmt):
    cfg = sessions_config()
    site = SiteLog(tmp_path / "site.sqlite", "t", cfg, Case.load, log=lambda m: None)
    run_site(cfg, Case.load, 1, site, make_policy("greedy"))
    # A site that does not learn records its transitions all the same (to learn from later).
    assert site.db.execute("SELECT COUNT(*) FROM transitions").fetchone()[0] == control_steps(cfg, 1) - 1
    stays = closed_stays(site.db)
    records = session_records(stays, cfg, "t")
    path = write_sessions(tmp_path / ("s.csv" if fmt == "acn-csv" else "s.json"), records, fmt)
    back = read_sessions(path)
    assert back.problems == () and len(back.records) == len(records)
    assert sorted(back.records, key=lambda x: x.session_id) == sorted(records, key=lambda x: x.session_id)
    # ... and replayed from the same day, they are the stays the stations produced, on the same grid.
    data = cfg.model_dump(mode="json")
    data["fleet"] |= {"sessions_file": str(path), "station_power_kw": {}}
    again = build_replay(resolve_sessions(parse_config(data)))
    orig = build_replay(cfg)
    left = orig.depart_min < cfg.time.calendar().day_start_min(1)
    key = lambda r, i: (r.stations[r.slot[i]], r.arrive_min[i], r.depart_min[i], r.declared_min[i])  # noqa: E731
    assert sorted(key(again, i) for i in range(again.n_sessions)) == sorted(
        key(orig, i) for i in np.flatnonzero(left))
    site.close()


def test_the_file_is_versioned_and_refuses_what_it_cannot_read(tmp_path):
    db = connect(tmp_path / "a.sqlite")
    assert db.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    write_meta(db, "a", Case.load, sessions_config())
    with pytest.raises(HistoryError, match="site 'a'"):
        write_meta(db, "b", Case.load, sessions_config())
    db.execute("PRAGMA user_version = 99")
    db.close()
    with pytest.raises(HistoryError, match="schema 99"):
        connect(tmp_path / "a.sqlite")
    (tmp_path / "b.sqlite").write_text("not a database at all, but long enough to be read as one " * 40)
    with pytest.raises(HistoryError, match="not a site history"):
        connect(tmp_path / "b.sqlite")
    with pytest.raises(HistoryError, match="no such site history"):
        connect(tmp_path / "c.sqlite", create=False)


WRITER = textwrap.dedent("""
    import sys, time
    from common.model.config import Case
    from services.aggregator.history import connect
    db = connect(sys.argv[1])
    k = 0
    while True:
        with db:  # one control step: its row and a stay, in one transaction
            db.execute("INSERT INTO steps VALUES (?, 0, ?, 1, 0, 2, 1, 5.0, 5.0, 'greedy', NULL, 0, 0, 1, 0, ?)",
                       (float(k), k, time.time()))
            db.execute("INSERT INTO stays (ev_id, station_id, plugged_s, requested_kwh, max_kw, last_seen_s, "
                       "last_need_kwh) VALUES ('e', 's', ?, 1, 1, ?, 1)", (float(k), float(k)))
        print(k, flush=True)
        k += 1
""")


def test_kill_9_loses_at_most_the_step_in_flight(tmp_path):
    path = tmp_path / "site.sqlite"
    connect(path).close()
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True,
                            cwd=os.getcwd(), env={**os.environ, "PYTHONPATH": os.getcwd()})
    try:
        last = -1
        deadline = time.monotonic() + 30
        while last < 300 and time.monotonic() < deadline:
            last = int(proc.stdout.readline())
        os.kill(proc.pid, signal.SIGKILL)  # mid-step, most likely: it commits a step every few hundred µs
    finally:
        proc.wait(10)
    assert last >= 300
    db = connect(path)
    steps = column(db, "SELECT step FROM steps ORDER BY step")
    stays = int(db.execute("SELECT COUNT(*) FROM stays").fetchone()[0])
    assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert steps.tolist() == list(range(steps.size))  # every committed step, in order, none torn
    assert stays == steps.size and steps.size >= last + 1  # each step's rows whole; all that were said done


def test_a_restarted_recorder_goes_on_with_the_stays_still_open(tmp_path):
    """A stay seen plugged again after a restart is the same stay (its plug-in as first recorded); one whose EV
    is first seen unplugged ended while nobody watched: closed with what was last seen of it."""
    cfg = sessions_config()
    t0 = cfg.time.local_epoch().timestamp() + 8 * 3600

    def status(ev: str, t: float, plugged: bool, need: float) -> EVStatus:
        return EVStatus(seq=int(t), time=t, ev_id=ev, station_id=f"st-{ev}", plugged=plugged,
                        departure=t0 + 4 * 3600 if plugged else None, energy_needed_kwh=need,
                        energy_to_full_kwh=20.0 if plugged else None, power_kw=0.0, max_power_kw=7.0)

    def aggregator():
        db = connect(tmp_path / "site.sqlite")
        core = AggregatorCore(cfg, Case.load, make_policy("greedy"))
        rec = SiteRecorder(db, cfg, Case.load)
        core.history = rec
        return db, core, rec

    db, core, rec = aggregator()
    for ev in ("a", "b"):
        core.on_status(status(ev, t0, True, 10.0))
    core.control_live(t0, 90.0)
    core.on_status(status("b", t0 + 600, True, 8.0))
    core.control_live(t0 + 600, 90.0)
    rec.commit()
    db.close()  # the aggregator dies here (everything it saw is committed)
    db, core, rec = aggregator()
    core.on_status(status("a", t0 + 1800, True, 9.0))  # still plugged: the same stay
    core.on_status(status("b", t0 + 1800, False, 3.0))  # gone while nobody watched
    core.control_live(t0 + 1800, 90.0)
    core.on_status(status("a", t0 + 3600, False, 0.0))
    core.control_live(t0 + 3600, 90.0)
    rec.commit()
    rows = {r[0]: r[1:] for r in db.execute(
        "SELECT ev_id, plugged_s, unplugged_s, delivered_kwh, short_kwh, outcome, closed_unseen FROM stays")}
    assert len(rows) == 2
    assert rows["a"] == (t0, t0 + 3600, 10.0, 0.0, "served", 0)
    assert rows["b"] == (t0, t0 + 1800, 7.0, 3.0, "left_early", 1)
    assert core.stays.began_min[core.intake.slot_of["a"]] == (t0 - core.clock.epoch_s) / 60.0  # its plug-in, restored


def test_a_station_that_went_quiet_and_came_back_keeps_its_stays(tmp_path):
    """Presence takes a silent station's EVs out (`drop_sources`); when it reports again, a stay it still holds is
    the same stay, and one that ended meanwhile is closed unseen."""
    cfg = sessions_config()
    t0 = cfg.time.local_epoch().timestamp() + 8 * 3600
    db = connect(tmp_path / "site.sqlite")
    core = AggregatorCore(cfg, Case.load, make_policy("greedy"))
    rec = SiteRecorder(db, cfg, Case.load)
    core.history = rec

    def status(ev: str, t: float, plugged: bool, need: float) -> EVStatus:
        return EVStatus(seq=int(t), time=t, ev_id=ev, station_id="wb", plugged=plugged,
                        departure=t0 + 4 * 3600 if plugged else None, energy_needed_kwh=need,
                        energy_to_full_kwh=20.0 if plugged else None, power_kw=0.0, max_power_kw=7.0)

    for ev in ("c", "d"):
        core.on_status(status(ev, t0, True, 10.0))
    core.control_live(t0, 90.0)
    assert core.drop_sources({"wb"}) == 2
    core.on_status(status("c", t0 + 1200, True, 9.0))
    core.on_status(status("d", t0 + 1200, False, 2.0))
    core.control_live(t0 + 1200, 90.0)
    rec.commit()
    rows = {r[0]: r[1:] for r in db.execute("SELECT ev_id, plugged_s, unplugged_s, outcome, closed_unseen FROM stays")}
    assert rows == {"c": (t0, None, "open", 0), "d": (t0, t0 + 1200, "left_early", 1)}


def test_nights_fall_on_local_midnights_and_a_dst_day_has_its_own_steps(tmp_path):
    """2020-03-08 in Los Angeles has 23 hours: 69 control steps, and its night starts at the next local midnight."""
    cfg = sessions_config("2020-03-07")
    site = _learning(tmp_path, cfg)
    run_site(cfg, Case.load, 3, site, site.policy)
    cal = cfg.time.calendar()
    per_day = dict(site.db.execute("SELECT day, COUNT(*) FROM steps GROUP BY day").fetchall())
    assert per_day == {0: 72, 1: 69, 2: 72}
    assert site.spawned == [(0, cal.epoch_s + 60.0 * cal.day_start_min(1)),
                            (1, cal.epoch_s + 60.0 * cal.day_start_min(2))]
    assert cal.day_start_min(2) - cal.day_start_min(1) == 23 * 60
    # The transitions follow the day's own steps: none across the missing hour, none twice.
    keys = site.db.execute("SELECT day, step FROM transitions ORDER BY day, step").fetchall()
    assert [k for k in keys if k[0] == 1] == [(1, i) for i in range(69)]
    steps = site.db.execute("SELECT day, step FROM steps ORDER BY time_s").fetchall()
    assert steps == [(d, i) for d, n in ((0, 72), (1, 69), (2, 72)) for i in range(n)]  # each day's own index
    site.close()


def test_exploration_stays_in_the_window_and_never_takes_a_critical_evs_power(tmp_path):
    cfg = sessions_config()
    site = _learning(tmp_path, cfg, explore=1.0)
    seen = {"explored": 0, "forced": 0, "choice": 0}

    def check(core) -> None:
        d, cmd = core.decision, core.commands
        a0 = site.policy.incumbent(d)
        assert d.n_min <= core.action <= d.n_max and abs(core.action - a0) <= site.width
        forced = np.flatnonzero(cmd.forced & core.view.plugged)
        assert cmd.on[forced].all()  # U first: a critical EV charges whatever the action
        seen["explored"] += site.policy.explored
        seen["forced"] += forced.size
        seen["choice"] += d.n_max > d.n_min

    run_site(cfg, Case.load, 1, site, site.policy, on_step=check)
    assert seen["explored"] >= seen["choice"] // 2 > 5 and seen["forced"] > 0
    assert column(site.db, "SELECT SUM(explored) FROM steps")[0] == seen["explored"]
    off = SitePolicy(0.0, 2)  # --explore 0: the incumbent's action, always
    off.reset(cfg, Case.load)
    assert off.epsilon == 0.0 and off.name == "greedy"
    site.close()


@pytest.mark.parametrize("late", [False, True], ids=["on_time", "late"])
def test_a_step_s_reward_is_the_case_s_over_its_metered_steps_revised_when_the_metering_is_late(tmp_path, late):
    """A transition's reward is the case's over the control step's simulation steps, from the metered power the
    stations reported for each. Live, a step's last statuses may come just after the decision that closes it:
    the transition is written with the power held, and revised at the next step."""
    cfg = sessions_config()
    site = _learning(tmp_path, cfg)
    run_site(cfg, Case.load, 1, site, site.policy, steps=61, late=late)
    rows = dict(((d, s), r) for d, s, r in site.db.execute("SELECT day, step, reward FROM transitions"))
    assert len(rows) == 30  # decisions at steps 0, 2, … 60; the last has no successor yet
    sig = site.db.execute("SELECT step_s, fleet_kw, reference_kw FROM signals ORDER BY step_s").fetchall()
    eps, step_s = cfg.time.calendar().epoch_s, cfg.time.sim_step_min * 60.0
    by = {round((t - eps) / step_s): (p, ref) for t, p, ref in sig}

    def r_of(i: int, held: bool = False) -> float:
        power = [by[2 * i][0], by[2 * i][0] if held else by[2 * i + 1][0]]
        return sum(reward(Case.load, p, by[k][1] or 0.0) for p, k in zip(power, (2 * i, 2 * i + 1), strict=True))

    last = max(rows)
    for (day, i), r in rows.items():
        if late and (day, i) == last:  # written with step 59's metering still to come: step 58's held
            assert r == pytest.approx(r_of(i, held=True), rel=1e-12, abs=1e-9) and r != pytest.approx(r_of(i))
        else:
            assert r == pytest.approx(r_of(i), rel=1e-12, abs=1e-9)
    site.close()


def test_a_site_history_of_another_case_is_refused(tmp_path):
    cfg = sessions_config()
    SiteLog(tmp_path / "site.sqlite", "t", cfg, Case.load, log=lambda m: None).close()
    with pytest.raises(HistoryError, match="case load"):
        SiteLog(tmp_path / "site.sqlite", "t", cfg, Case.ramp, log=lambda m: None)
