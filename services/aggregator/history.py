"""The site's own history: one SQLite file per site (docs/services.md, "The site's history").

What the aggregator saw, as the stations reported it, and what it did:

- **stays**: one row per stay — EV id (a gateway keying EVs by id token records the token), station,
  driver (where the view knows one), plug-in (the first status showing it plugged), declared departure
  and energy at plug-in, the real unplug (the first status showing it unplugged), what it was delivered
  (the energy needed at plug-in less what it lacked when it left), what it lacked and whose that is
  (`services.aggregator.stays`: served, deadline_miss, left_early), overstay;
- **signals**: per simulation step of the site's clock, the fleet's metered power, the purchased curve it
  had and the PV it measured (the gate replays the site's days with these, `common.model.recorded`);
- **steps**: per control step, the decision (action, H, the policy and model, explored or not) and its
  timing (how late it started, how long it took, whether a nightly refit was running);
- **transitions** (`--learn`: `services.aggregator.learn.ExperienceStore`'s table), **models**, **decisions**
  (the gate's, with their figures), **incumbents** (who drives, append-only: the last row is in force) and
  **nights** (the nightly refits run).

Durability: WAL with `synchronous=NORMAL` — a commit survives a crash of the process (kill -9; not a power
cut). The recorder writes one transaction per control step (lockstep: per tick), so a kill loses at most
the step in flight. Versioned: `PRAGMA user_version` is `SCHEMA_VERSION`; another is refused with one line.
"""

from __future__ import annotations

import json
import math
import sqlite3
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from common.model.config import Case, Config, parse_config
from common.model.rewards import reward
from common.model.sessions import SessionRecord
from common.model.station_report import ENERGY_EPS_KWH
from common.wire.messages import PVSample
from services.aggregator.stays import outcome

SCHEMA_VERSION = 1
EXPERIENCE_SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    run TEXT PRIMARY KEY, case_name TEXT NOT NULL, features TEXT NOT NULL, config_digest TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS transitions (
    run TEXT NOT NULL, day INTEGER NOT NULL, step INTEGER NOT NULL,
    state BLOB NOT NULL, n_min INTEGER NOT NULL, n_max INTEGER NOT NULL, rhat BLOB NOT NULL, energy BLOB NOT NULL,
    action INTEGER NOT NULL, reward REAL NOT NULL,
    next_state BLOB NOT NULL, next_n_min INTEGER NOT NULL, next_n_max INTEGER NOT NULL, next_rhat BLOB NOT NULL,
    next_energy BLOB NOT NULL,
    recorded_at REAL NOT NULL,
    PRIMARY KEY (run, day, step)
) WITHOUT ROWID;
"""
SITE_DB = "site.sqlite"  # the default name, in the aggregator's --out
# An open stay's latest need and status are written this often (site s): what a restart closes it with when it
# ended unseen and the EV is not seen unplugged (rare: it came back into another stay meanwhile).
PROGRESS_S = 6 * 3600.0
SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS stays (
    id INTEGER PRIMARY KEY, ev_id TEXT NOT NULL, station_id TEXT NOT NULL, driver_id TEXT,
    plugged_s REAL NOT NULL, declared_s REAL, requested_kwh REAL NOT NULL, to_full_kwh REAL, max_kw REAL NOT NULL,
    unplugged_s REAL, delivered_kwh REAL, short_kwh REAL, outcome TEXT NOT NULL DEFAULT 'open',
    overstay INTEGER NOT NULL DEFAULT 0, last_seen_s REAL NOT NULL, last_need_kwh REAL NOT NULL,
    closed_unseen INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS stays_by_unplug ON stays(unplugged_s);
CREATE TABLE IF NOT EXISTS signals (
    step_s REAL PRIMARY KEY, fleet_kw REAL, reference_kw REAL, pv_kw REAL, forecast_class INTEGER,
    weather_class INTEGER
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS steps (
    time_s REAL PRIMARY KEY, day INTEGER NOT NULL, step INTEGER NOT NULL, action INTEGER NOT NULL,
    n_min INTEGER NOT NULL, n_max INTEGER NOT NULL, n_plugged INTEGER NOT NULL, fleet_kw REAL NOT NULL,
    signal_kw REAL, policy TEXT NOT NULL, model INTEGER, explored INTEGER NOT NULL DEFAULT 0,
    late_ms REAL, compute_ms REAL, refit INTEGER NOT NULL DEFAULT 0, recorded_s REAL NOT NULL
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS models (
    id INTEGER PRIMARY KEY, created_s REAL NOT NULL, night INTEGER, path TEXT NOT NULL, drivers_path TEXT,
    trained_days INTEGER NOT NULL, n_transitions INTEGER NOT NULL, note TEXT NOT NULL DEFAULT ''
);
CREATE TABLE IF NOT EXISTS decisions (
    id INTEGER PRIMARY KEY, time_s REAL NOT NULL, night INTEGER, candidate INTEGER NOT NULL, incumbent INTEGER,
    promoted INTEGER NOT NULL, reason TEXT NOT NULL, figures TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS incumbents (
    id INTEGER PRIMARY KEY, time_s REAL NOT NULL, model INTEGER, why TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS nights (
    day INTEGER PRIMARY KEY, started_s REAL NOT NULL, finished_s REAL, pid INTEGER, status TEXT NOT NULL
);
"""


class HistoryError(RuntimeError):
    """A site history that cannot be used here; the message is one readable line."""


def connect(path: Path, create: bool = True) -> sqlite3.Connection:
    """A connection to a site history, schema checked (and created when `create`)."""
    path = Path(path)
    if not create and not path.is_file():
        raise HistoryError(f"{path}: no such site history")
    if create:
        path.parent.mkdir(parents=True, exist_ok=True)
    try:
        db = sqlite3.connect(path, timeout=30.0)
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL: a commit survives a crash of the process
        version = int(db.execute("PRAGMA user_version").fetchone()[0])
    except sqlite3.DatabaseError as exc:
        raise HistoryError(f"{path}: not a site history ({exc})") from None
    if version not in (0, SCHEMA_VERSION):
        db.close()
        raise HistoryError(f"{path}: site history schema {version}, this evfleet reads {SCHEMA_VERSION}")
    if version == 0:
        if not create:
            db.close()
            raise HistoryError(f"{path}: not a site history (no schema version)")
        with db:
            db.executescript(SCHEMA + EXPERIENCE_SCHEMA)
            db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
    return db


@dataclass(frozen=True)
class SiteMeta:
    """What a history says of its site: name, case, configuration (the latest the aggregator ran with)."""

    site: str
    case: Case
    config: Config
    learner: dict  # --learn: the learner's parameters (services.aggregator.nightly)
    learning: dict  # --learn: how the site learns ("drivers": it plans with a driver model, refitted nightly)

    @property
    def plans_with_drivers(self) -> bool:
        return bool(self.learning.get("drivers") or self.learner.get("driver_features"))


def write_meta(db: sqlite3.Connection, site: str, case: Case, config: Config, learner: dict | None = None,
               learning: dict | None = None) -> None:
    """Record the site, case and configuration; a history of another site or case is refused."""
    rows = dict(db.execute("SELECT key, value FROM meta").fetchall())
    if rows and (rows.get("site"), rows.get("case")) != (site, Case(case).value):
        raise HistoryError(f"the site history is of site {rows.get('site')!r}, case {rows.get('case')}, not "
                           f"{site!r}, {Case(case).value}")
    values = {"site": site, "case": Case(case).value, "config": config.model_dump_json(),
              "timezone": config.time.timezone}
    if learner is not None:
        values["learner"] = json.dumps(learner, sort_keys=True)
    if learning is not None:
        values["learning"] = json.dumps(learning, sort_keys=True)
    if not rows:
        values["created_s"] = repr(time.time())
    with db:
        db.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)", list(values.items()))


def read_meta(db: sqlite3.Connection, path: Path | str = "the site history") -> SiteMeta:
    rows = dict(db.execute("SELECT key, value FROM meta").fetchall())
    if "config" not in rows:
        raise HistoryError(f"{path}: no site recorded yet")
    return SiteMeta(rows["site"], Case(rows["case"]), parse_config(json.loads(rows["config"])),
                    json.loads(rows.get("learner", "{}")), json.loads(rows.get("learning", "{}")))


# -- the recorder: what the aggregator core tells it, one transaction per step ------------------------------------


class SiteRecorder:
    """Records stays, signals and steps from an `AggregatorCore` (its `history` observer) into a site history.

    The core calls `statuses` and `pv` as it applies them; the loop calls `control_step` (live) or `tick`
    (lockstep) after publishing, then `commit`. A restarted aggregator continues the stays still open in the
    file: a stay seen plugged again at the same station with the same declared departure is the same stay
    (its plug-in as recorded); one whose EV shows up unplugged, or plugged into another stay, is closed with
    what was last seen of it (`closed_unseen`).
    """

    def __init__(self, db: sqlite3.Connection, config: Config, case: Case) -> None:
        self.db, self.config, self.case = db, config, Case(case)
        self.clock_epoch_s = config.time.local_epoch().timestamp()
        self.step_s = config.time.sim_step_min * 60.0
        self.spc = config.time.steps_per_control
        n = 16
        self.stay = np.zeros(n, dtype=np.int64)  # per core slot: its open stay's id (0: none)
        self.requested = np.zeros(n)
        self.last_need = np.zeros(n)
        self.last_seen = np.zeros(n)
        self.open: dict[int, tuple] = {}  # per core slot with an open stay: (id, station, declared_s, plugged_s)
        self.next_id = int(db.execute("SELECT COALESCE(MAX(id), 0) FROM stays").fetchone()[0]) + 1
        # Open stays of an earlier aggregator, by EV id: (id, station, declared_s, plugged_s, last_need, last_seen).
        self.orphans: dict[str, tuple] = {
            r[0]: tuple(r[1:]) for r in db.execute(
                "SELECT ev_id, id, station_id, declared_s, plugged_s, last_need_kwh, last_seen_s, requested_kwh "
                "FROM stays WHERE unplugged_s IS NULL")}
        self._inserts: list[tuple] = []
        self._closes: list[tuple] = []
        self._progress_at = -math.inf  # when the open stays' progress was last written (site s)
        self._signals: dict[float, dict[str, float | int | None]] = {}
        self._steps: list[tuple] = []
        self.stays_recorded = 0

    def _grow(self, n: int) -> None:
        m = self.stay.size
        if n <= m:
            return
        n = max(n, 2 * m)
        self.stay = np.concatenate([self.stay, np.zeros(n - m, dtype=np.int64)])
        for name in ("requested", "last_need", "last_seen"):
            setattr(self, name, np.concatenate([getattr(self, name), np.zeros(n - m)]))

    # -- inputs, as the core applies them

    def statuses(self, core, idx: np.ndarray, was: np.ndarray, at_min: np.ndarray, needed: np.ndarray) -> None:
        if not len(idx):
            return
        view = core.view
        self._grow(view.n)
        epoch = self.clock_epoch_s
        at_s = epoch + np.asarray(at_min, dtype=np.float64) * 60.0
        plugged = view.plugged[idx]
        began = plugged & ~was
        ended = was & ~plugged
        still = plugged & was
        if began.any():
            self._began(core, idx[began], at_s[began])
        if ended.any():
            self._ended(core, idx[ended], at_s[ended], np.asarray(needed)[ended])
        if still.any():  # kept in memory; written now and then (`PROGRESS_S`), for a stay a restart closes unseen
            s = idx[still]
            self.last_need[s] = view.energy_needed_kwh[s]
            self.last_seen[s] = at_s[still]
        # An EV seen unplugged that the view did not hold plugged (a restart, or its station back after presence took
        # it out): a stay of it still open ended while nobody watched.
        gone = ~plugged & ~was
        if gone.any() and (self.orphans or self.open):
            for slot, t, need in zip(idx[gone].tolist(), at_s[gone].tolist(), np.asarray(needed)[gone].tolist(),
                                     strict=True):
                orphan = self.orphans.pop(core.intake.ids[slot], None)
                if orphan is None and slot in self.open:
                    orphan = (*self.open.pop(slot), 0.0, t, float(self.requested[slot]))
                    self.stay[slot] = 0
                if orphan is not None:
                    self._close_orphan(orphan, t, need)
        # The fleet's metered power of the step the statuses' interval ended in (EVStatus.power_kw).
        step = self._step_of(float(np.max(at_s)) - 1e-6)
        self._signal(step)["fleet_kw"] = float(core.power.sum())

    def _began(self, core, slots: np.ndarray, at_s: np.ndarray) -> None:
        view, stays = core.view, core.stays
        for slot, t in zip(slots.tolist(), at_s.tolist(), strict=True):
            ev, station = core.intake.ids[slot], view.station_id[slot] or core.intake.source[slot] or ""
            declared = None if stays.assumed_departure[slot] else self.clock_epoch_s + view.declared_min[slot] * 60.0
            orphan = self.orphans.pop(ev, None)
            if orphan is None and self.stay[slot]:  # still open here: its station went quiet (presence), is back
                orphan = (*self.open.pop(slot), float(self.last_need[slot]), float(self.last_seen[slot]),
                          float(self.requested[slot]))
            if orphan is not None:
                sid, o_station, o_declared, o_plugged, o_need, o_seen, o_req = orphan
                # The same stay: the same station and declared departure, and no more energy needed than when last
                # written (a stay's need only goes down). A car that left and came back like that while nobody
                # watched is taken for the same stay: statuses carry no session id to tell.
                same = o_station == station and ((o_declared is None) == (declared is None)) and (
                    declared is None or abs(o_declared - declared) < self.step_s) and (
                    view.energy_needed_kwh[slot] <= o_need + ENERGY_EPS_KWH)
                if same:  # the stay an earlier aggregator (or this one) saw begin: it goes on, from its own plug-in
                    self.stay[slot], self.requested[slot] = sid, o_req
                    self.open[slot] = (sid, o_station, o_declared, o_plugged)
                    began_min = (o_plugged - self.clock_epoch_s) / 60.0
                    stays.began_min[slot] = began_min
                    view.arrived_min[slot] = began_min
                    view.first_need_kwh[slot] = o_req
                    self.last_need[slot], self.last_seen[slot] = view.energy_needed_kwh[slot], t
                    continue
                self._close_orphan(orphan, max(o_seen, t - self.step_s), o_need)  # it left before this stay began
            sid = self.next_id
            self.next_id += 1
            self.stay[slot] = sid
            self.open[slot] = (sid, station, declared, t)
            req = float(view.first_need_kwh[slot])
            self.requested[slot] = req
            self.last_need[slot], self.last_seen[slot] = req, t
            to_full = float(view.energy_to_full_kwh[slot])
            self._inserts.append((sid, ev, station, view.driver_id[slot], t, declared, req,
                                  None if stays.assumed_full[slot] else to_full, float(view.max_power_kw[slot]),
                                  t, req))

    def _ended(self, core, slots: np.ndarray, at_s: np.ndarray, lacked: np.ndarray) -> None:
        planned_min = core.stays.planned_min(slots)
        at_min = (at_s - self.clock_epoch_s) / 60.0
        miss, early = outcome(lacked, at_min, planned_min)
        declared = core.stays.declared_min[slots]
        for j, slot in enumerate(slots.tolist()):
            sid = int(self.stay[slot])
            if not sid:
                continue  # a stay that began before the file knew of it (no history then)
            short = float(lacked[j]) if lacked[j] > ENERGY_EPS_KWH else 0.0
            kind = "deadline_miss" if miss[j] else "left_early" if early[j] else "served"
            over = bool(not math.isnan(declared[j]) and at_min[j] > declared[j]
                        and not core.stays.assumed_departure[slot])
            self._closes.append((float(at_s[j]), max(0.0, float(self.requested[slot]) - short), short, kind, int(over),
                                 0, sid))
            self.stay[slot] = 0
            self.open.pop(slot, None)

    def _close_orphan(self, orphan: tuple, at_s: float, lacked: float) -> None:
        sid, _, declared, _, _, _, req = orphan
        short = lacked if lacked > ENERGY_EPS_KWH else 0.0
        kind = "served" if not short else "deadline_miss" if declared is None or at_s >= declared else "left_early"
        self._closes.append((at_s, max(0.0, req - short), short, kind, int(declared is not None and at_s > declared),
                             1, sid))

    def pv(self, core, msg: PVSample) -> None:
        row = self._signal(round((msg.time - self.clock_epoch_s) / self.step_s))  # stamped with its interval's start
        row["pv_kw"] = float(msg.power_kw)
        if msg.weather_class is not None:
            row["forecast_class"] = int(msg.weather_class)
        if msg.observed_class is not None:
            row["weather_class"] = int(msg.observed_class)

    # -- steps

    def _step_of(self, t_s: float) -> int:
        """The simulation step of the interval that ended at `t_s`."""
        return math.ceil((t_s - self.clock_epoch_s) / self.step_s) - 1

    def _signal(self, step: int) -> dict:
        key = self.clock_epoch_s + step * self.step_s
        row = self._signals.get(key)
        if row is None:
            row = self._signals[key] = {}
        return row

    def control_step(self, core, now_s: float, model: int | None = None, explored: bool = False,
                     late_s: float | None = None, compute_s: float | None = None, refit: bool = False) -> tuple:
        """Record the control step just decided at `now_s` (live); returns its (day, index in the day)."""
        d = core.decision
        now_min = (now_s - self.clock_epoch_s) / 60.0
        cal = core.calendar
        day = cal.day_of_min(now_min)
        index = int((now_min - cal.day_start_min(day)) // self.config.time.control_step_min)
        k = math.floor(now_min / self.config.time.sim_step_min)
        if core.reference is not None:  # the purchased curve the site had for the steps it now decides on
            for j in range(k, k + self.spc):
                v = core.reference.steps(j, 1)[0]
                self._signal(j)["reference_kw"] = None if math.isnan(v) else float(v)
        forecast = core.control.forecast_class
        if forecast is not None:
            self._signal(k).setdefault("forecast_class", int(forecast))
        tel_kw = float(core.power.sum())
        signal = None if core.reference is None else core.control.reference_at(int(now_min // 1))
        self._steps.append((now_s, day, index, int(core.action), int(d.n_min), int(d.n_max),
                            int(np.count_nonzero(core.view.plugged)), tel_kw, signal, core.policy.name, model,
                            int(explored), None if late_s is None else 1000.0 * late_s,
                            None if compute_s is None else 1000.0 * compute_s, int(refit), time.time()))
        return day, index

    def tick(self, core, tick, out) -> bool:
        """Lockstep: the step the tick closed (its telemetry: metered power, signal) and the decision it made;
        whether the tick made a decision (or ended the run): the loop commits then, a transaction a control step."""
        t = out.telemetry
        if t is not None:
            row = self._signal(t.step)
            row["fleet_kw"] = float(t.fleet_kw)
            if t.reference_kw is not None:
                row["reference_kw"] = float(t.reference_kw)
            if t.pv_kw is not None:
                row["pv_kw"] = float(t.pv_kw)
            if core.control.forecast_class is not None:
                row["forecast_class"] = int(core.control.forecast_class)
        decided = not tick.end and tick.step % self.spc == 0 and core.decision is not None
        if decided:
            self.control_step(core, tick.time)
        return decided or tick.end

    def reward_of(self, day: int, index: int) -> float | None:
        """The reward of a control step from the signals recorded (and pending) for its simulation steps, the
        metered power held where a step's statuses have not come yet; None when nothing is recorded."""
        cal = self.config.time.calendar()
        first = (cal.day_start_min(day) + index * self.config.time.control_step_min) // self.config.time.sim_step_min
        rows = signal_rows(self.db, self.clock_epoch_s + first * self.step_s,
                           self.clock_epoch_s + (first + self.spc - 1) * self.step_s, self._signals)
        if not rows:
            return None
        held = None
        total = 0.0
        for j in range(self.spc):
            r = rows.get(self.clock_epoch_s + (first + j) * self.step_s, {})
            p = r.get("fleet_kw", held)
            held = p
            if p is None:
                return None
            sig = r.get("pv_kw") if self.case is Case.pv else r.get("reference_kw")
            total += float(reward(self.case, p, 0.0 if sig is None else sig))
        return total

    def commit(self) -> None:
        """Write everything recorded since the last commit in one transaction."""
        with self.db:
            self.flush()

    def flush(self) -> None:
        """`commit`'s writes, inside the caller's transaction."""
        db = self.db
        if self._inserts:
            db.executemany("INSERT OR IGNORE INTO stays (id, ev_id, station_id, driver_id, plugged_s, declared_s, "
                           "requested_kwh, to_full_kwh, max_kw, last_seen_s, last_need_kwh) "
                           "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", self._inserts)
            self.stays_recorded += len(self._inserts)
        now = float(self.last_seen.max()) if self.last_seen.size else 0.0
        if now >= self._progress_at + PROGRESS_S:
            self._progress_at = now
            open_ = np.flatnonzero(self.stay > 0)
            db.executemany("UPDATE stays SET last_seen_s = ?, last_need_kwh = ? WHERE id = ?",
                           zip(self.last_seen[open_].tolist(), self.last_need[open_].tolist(),
                               self.stay[open_].tolist(), strict=True))
        if self._closes:
            db.executemany("UPDATE stays SET unplugged_s = ?, delivered_kwh = ?, short_kwh = ?, outcome = ?, "
                           "overstay = ?, closed_unseen = ?, last_seen_s = ? WHERE id = ?",
                           [(*c[:-1], c[0], c[-1]) for c in self._closes])
        for key, row in self._signals.items():
            if not row:
                continue
            cols = sorted(row)
            db.execute(f"INSERT INTO signals (step_s, {', '.join(cols)}) VALUES (?{', ?' * len(cols)}) "
                       f"ON CONFLICT(step_s) DO UPDATE SET {', '.join(f'{c} = excluded.{c}' for c in cols)}",
                       (key, *(row[c] for c in cols)))
        if self._steps:
            db.executemany("INSERT OR REPLACE INTO steps VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                           self._steps)
        self._inserts, self._closes, self._steps = [], [], []
        self._signals = {}


def signal_rows(db: sqlite3.Connection, from_s: float, to_s: float,
                pending: dict[float, dict] | None = None) -> dict[float, dict]:
    """The signals recorded for the steps starting in [from_s, to_s] (and those still `pending`), by start."""
    out: dict[float, dict] = {}
    for step_s, fleet, ref, pv, fc, wc in db.execute(
            "SELECT step_s, fleet_kw, reference_kw, pv_kw, forecast_class, weather_class FROM signals "
            "WHERE step_s BETWEEN ? AND ?", (from_s - 1e-3, to_s + 1e-3)):
        vals = {"fleet_kw": fleet, "reference_kw": ref, "pv_kw": pv, "forecast_class": fc, "weather_class": wc}
        out[step_s] = {k: v for k, v in vals.items() if v is not None}
    for key, row in (pending or {}).items():
        if from_s - 1e-3 <= key <= to_s + 1e-3:
            out.setdefault(key, {}).update({k: v for k, v in row.items() if v is not None})
    return out


# -- reading it back: the stays as sessions ---------------------------------------------------------------------


@dataclass(frozen=True)
class StayRow:
    """A closed stay as recorded."""

    id: int
    ev_id: str
    station_id: str
    driver_id: str | None
    plugged_s: float
    declared_s: float | None
    requested_kwh: float
    max_kw: float
    unplugged_s: float
    delivered_kwh: float
    short_kwh: float
    outcome: str
    closed_unseen: bool


def closed_stays(db: sqlite3.Connection, until_s: float = math.inf) -> list[StayRow]:
    """The stays that had ended by `until_s`, by station, then plug-in."""
    rows = db.execute(
        "SELECT id, ev_id, station_id, driver_id, plugged_s, declared_s, requested_kwh, max_kw, unplugged_s, "
        "delivered_kwh, short_kwh, outcome, closed_unseen FROM stays "
        "WHERE unplugged_s IS NOT NULL AND unplugged_s <= ? ORDER BY station_id, plugged_s",
        (until_s if math.isfinite(until_s) else 1e18,)).fetchall()
    return [StayRow(*r[:12], bool(r[12])) for r in rows]


def session_records(stays: list[StayRow], config: Config, site: str, user_id: str = "driver") -> list[SessionRecord]:
    """The stays as sessions of the ACN files (`common.model.acn`): `user_id` "driver" (the driver where known),
    "ev" (the EV id: a gateway keying EVs by id token) or "none"."""
    zone = config.time.calendar().zone
    out = []
    for s in stays:
        who = s.driver_id if user_id == "driver" else s.ev_id if user_id == "ev" else None
        declared = None if s.declared_s is None or s.declared_s <= s.plugged_s else \
            datetime.fromtimestamp(s.declared_s, zone)
        departure = max(s.unplugged_s, s.plugged_s + 1.0)
        out.append(SessionRecord(
            session_id=f"{site}-{s.id}", station_id=s.station_id, arrival=datetime.fromtimestamp(s.plugged_s, zone),
            departure=datetime.fromtimestamp(departure, zone), delivered_kwh=max(0.0, s.delivered_kwh),
            requested_kwh=s.requested_kwh if s.requested_kwh > 0 and declared is not None else None,
            declared_departure=declared, user_id=who))
    return out


def station_power(stays: list[StayRow]) -> dict[str, float]:
    """Each station's power as its stays reported it (the most seen)."""
    out: dict[str, float] = {}
    for s in stays:
        if s.max_kw > 0:
            out[s.station_id] = max(out.get(s.station_id, 0.0), s.max_kw)
    return out
