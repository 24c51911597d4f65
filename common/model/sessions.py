"""Recorded charging sessions as the fleet (docs/design.md §9.6): read, select, replay.

A second implementation of the simulated fleet's interface (`common.model.fleet.Fleet`: `reset`,
`advance_events`, `report`, `charge`, `tick`), so that the simulator, the oracle, the learner and
the simulated stations of `evfleet up` take a replay of real sessions unchanged.

**Files.** The CSV(.gz) of the bundled Caltech file (`arrival, departure, requested_energy (kWh),
delivered_energy (kWh), station_id, session_id, estimated_departure, claimed`, timestamps with
their UTC offset) or the JSON export of the ACN-Data site (`_items` with `connectionTime`,
`disconnectTime`, `kWhDelivered`, `stationID`, `sessionID`, `userInputs[…].kWhRequested`,
`requestedDeparture`; the last user input counts). A row that cannot be read is reported by line
(CSV) or item (JSON) with its reason and skipped; a file with no usable session is an error.

**A session** is one stay at one station: the EV plugs in at `arrival`, declares
`estimated_departure` (the only departure the aggregator sees) and its request, and unplugs at the
real `departure`. A session without a user input (`claimed` false, or no `userInputs`; the CSV's
fields are then filled in from the truth, so they are not read) requests `fleet.sessions_default_kwh`
and declares the site's default stay (`site.default_stay_h`), flagged `assumed`.

**Energy** *(our choice)*: a session takes at most what its driver requested: the request is both
its target and its room (the car takes no more; its battery is unknown). What the real site
delivered (`delivered_energy`) is kept for comparison only, never seen by a controller.

**The grid.** Every instant is rounded to the nearest simulation step of absolute time (the steps
are real intervals, so daylight saving needs nothing more); a stay lasts at least one step, a
declared departure is at least one step after the plug-in, and a session that would start before
the previous one at its station has left, or as it leaves, starts a step after it (so that the
station is seen free between two cars, as the aggregator measures stays from statuses). One EV slot per station id
(sorted), `fleet.n_evs` = the file's stations; the replay starts empty at the epoch, the local
midnight of `fleet.sessions_start` (default: the file's first day), and takes the sessions that
arrive from then on. `resolve_sessions` puts both into the configuration.
"""

from __future__ import annotations

import csv
import gzip
import io
import json
import math
from dataclasses import dataclass, field
from datetime import datetime, time
from email.utils import parsedate_to_datetime
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np
from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from common.model.config import Config, ConfigError, parse_config
from common.model.driver_ids import driver_key
from common.model.fleet import NO_DEPARTURES, WORK, Departures, Fleet
from common.model.history import SessionTable
from common.model.station_report import ENERGY_EPS_KWH, Report

CSV_COLUMNS = ("arrival", "departure", "requested_energy (kWh)", "delivered_energy (kWh)", "station_id",
               "session_id", "estimated_departure", "claimed")
USER_COLUMNS = ("user_id", "userID")  # optional: the driver's id, where the data has one (ACN-Data's `userID`)
_REQUIRED_CSV = ("arrival", "departure", "delivered_energy (kWh)", "station_id", "session_id")
_MAX_KWH = 1e4
_SHOWN_PROBLEMS = 10


class SessionsError(ConfigError):
    """A sessions file that cannot be used; the message is one line naming the file."""


def _instant(value: object) -> object:
    """ISO 8601 (a space for the T allowed) or RFC 1123 ("Wed, 01 Jan 2020 13:28:07 GMT", the ACN-Data API)."""
    if isinstance(value, str) and value[:3].isalpha() and "," in value[:5]:
        try:
            return parsedate_to_datetime(value)
        except (TypeError, ValueError):
            raise ValueError(f"not a date and time: {value!r}") from None
    return value


class SessionRecord(BaseModel):
    """One session as read from a file (either format), validated."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    session_id: str = Field(min_length=1, max_length=256)
    station_id: str = Field(min_length=1, max_length=256)
    arrival: AwareDatetime
    departure: AwareDatetime
    delivered_kwh: float = Field(ge=0, le=_MAX_KWH, allow_inf_nan=False)
    requested_kwh: float | None = Field(default=None, gt=0, le=_MAX_KWH, allow_inf_nan=False)
    declared_departure: AwareDatetime | None = None
    user_id: str | None = Field(default=None, min_length=1, max_length=256)

    @field_validator("user_id", mode="before")
    @classmethod
    def _id_text(cls, v: object) -> object:
        return str(v) if isinstance(v, int) and not isinstance(v, bool) else v

    @field_validator("user_id")
    @classmethod
    def _driver_key(cls, v: str | None) -> str | None:
        # The driver as the wire names them (`EVStatus.driver_id`), so that a replay through the stations plans
        # with the same drivers as in process: ACN's digits as they are, anything else as its stable hash.
        return driver_key(v)

    @field_validator("arrival", "departure", "declared_departure", mode="before")
    @classmethod
    def _rfc1123(cls, v: object) -> object:
        return _instant(v)

    @model_validator(mode="after")
    def _ordered(self) -> SessionRecord:
        if self.departure <= self.arrival:
            raise ValueError("departure is not after arrival")
        if self.declared_departure is not None and self.declared_departure <= self.arrival:
            raise ValueError("estimated_departure is not after arrival")
        return self


@dataclass(frozen=True)
class Problem:
    """A row skipped: where (CSV line or JSON item) and why."""

    where: str
    reason: str

    def __str__(self) -> str:
        return f"{self.where}: {self.reason}"


@dataclass(frozen=True)
class SessionFile:
    """The usable sessions of a file (sorted by station, then arrival) and the rows skipped."""

    path: Path
    format: str  # "csv" or "json"
    rows: int  # rows (items) read
    records: tuple[SessionRecord, ...]
    problems: tuple[Problem, ...]

    @property
    def stations(self) -> list[str]:
        return sorted({r.station_id for r in self.records})

    def first_day(self, zone: ZoneInfo) -> datetime:
        return min(r.arrival for r in self.records).astimezone(zone)

    def report_line(self) -> str:
        """One line: what was read and skipped (the first reasons)."""
        line = f"{self.path}: {len(self.records)} sessions at {len(self.stations)} stations from {self.rows} rows"
        if self.problems:
            shown = "; ".join(str(p) for p in self.problems[:3])
            line += f"; {len(self.problems)} skipped ({shown}{'; …' if len(self.problems) > 3 else ''})"
        return line


def _one_line(exc: ValidationError) -> str:
    e = exc.errors()[0]
    where = ".".join(str(p) for p in e["loc"])
    msg = e["msg"].removeprefix("Value error, ")
    return f"{where}: {msg}" if where else msg


def _csv_record(row: dict[str, str]) -> dict:
    def cell(name: str) -> str | None:
        v = row.get(name)
        return v.strip() if v is not None and v.strip() != "" else None

    claimed = cell("claimed")
    if claimed is not None and claimed.lower() not in ("true", "false", "1", "0"):
        raise ValueError(f"claimed: not true or false: {claimed!r}")
    user_input = claimed is None or claimed.lower() in ("true", "1")
    out: dict = {"session_id": cell("session_id"), "station_id": cell("station_id"), "arrival": cell("arrival"),
                 "departure": cell("departure"), "delivered_kwh": cell("delivered_energy (kWh)"),
                 "user_id": next((v for c in USER_COLUMNS if (v := cell(c)) is not None), None)}
    if user_input:  # an unclaimed session's request and declared departure are the truth filled in: not read
        out["requested_kwh"] = cell("requested_energy (kWh)")
        out["declared_departure"] = cell("estimated_departure")
    return out


def _json_record(item: object) -> dict:
    if not isinstance(item, dict):
        raise ValueError("not an object")
    out: dict = {"session_id": item.get("sessionID"), "station_id": item.get("stationID"),
                 "arrival": item.get("connectionTime"), "departure": item.get("disconnectTime"),
                 "delivered_kwh": item.get("kWhDelivered"), "user_id": item.get("userID")}
    inputs = item.get("userInputs")
    if inputs is not None and not isinstance(inputs, list):
        raise ValueError("userInputs: not a list")
    if inputs:
        last = inputs[-1]
        if not isinstance(last, dict):
            raise ValueError("userInputs: an entry is not an object")
        out["requested_kwh"] = last.get("kWhRequested")
        out["declared_departure"] = last.get("requestedDeparture")
    return out


def _text(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SessionsError(f"cannot read sessions file {path}: {exc.strerror or exc}") from None
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as exc:
            raise SessionsError(f"{path}: a broken gzip file: {exc}") from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise SessionsError(f"{path}: not UTF-8 text (byte {exc.start})") from None


def _rows(path: Path, text: str) -> tuple[str, list[tuple[str, object]]]:
    """(format, [(where, raw row)]) of a file's text."""
    head = text.lstrip()[:1]
    if head in ("{", "["):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SessionsError(f"{path}: invalid JSON: {exc.msg} at line {exc.lineno}") from None
        items = data.get("_items") if isinstance(data, dict) else data
        if not isinstance(items, list):
            raise SessionsError(f"{path}: a JSON sessions file holds a list `_items` of sessions (the ACN-Data export)")
        return "json", [(f"item {i}", it) for i, it in enumerate(items)]
    reader = csv.DictReader(io.StringIO(text))
    header = reader.fieldnames or []
    missing = [c for c in _REQUIRED_CSV if c not in header]
    if missing:
        raise SessionsError(f"{path}: not an ACN sessions CSV: missing column(s) {', '.join(missing)} "
                            f"(expected {', '.join(CSV_COLUMNS)})")
    rows: list[tuple[str, object]] = []
    while True:
        try:
            row = next(reader)
        except StopIteration:
            break
        except csv.Error as exc:
            raise SessionsError(f"{path}: line {reader.line_num}: {exc}") from None
        rows.append((f"line {reader.line_num}", row))
    return "csv", rows


def read_sessions(path: Path | str) -> SessionFile:
    """Read and validate a sessions file; rows that cannot be used are kept as `problems`.

    Skipped: a row that does not validate (a missing or unreadable field, a departure not after the
    arrival, a negative energy …), a session id seen before, a session that overlaps the previous one
    at its station. Raises `SessionsError` (one line) for a file that cannot be read or holds no
    usable session.
    """
    path = Path(path)
    fmt, raw = _rows(path, _text(path))
    records: list[SessionRecord] = []
    problems: list[Problem] = []
    seen: set[str] = set()
    for where, row in raw:
        try:
            fields = _csv_record(row) if fmt == "csv" else _json_record(row)  # type: ignore[arg-type]
            rec = SessionRecord.model_validate({k: v for k, v in fields.items() if v is not None})
        except ValidationError as exc:
            problems.append(Problem(where, _one_line(exc)))
            continue
        except ValueError as exc:
            problems.append(Problem(where, str(exc)))
            continue
        if rec.session_id in seen:
            problems.append(Problem(where, f"session_id {rec.session_id!r} seen before"))
            continue
        seen.add(rec.session_id)
        records.append(rec)
    records.sort(key=lambda r: (r.station_id, r.arrival))
    kept: list[SessionRecord] = []
    for r in records:
        prev = kept[-1] if kept and kept[-1].station_id == r.station_id else None
        if prev is not None and r.arrival < prev.departure:
            problems.append(Problem(f"session {r.session_id}", f"overlaps session {prev.session_id} at station "
                                    f"{r.station_id}"))
            continue
        kept.append(r)
    if not kept:
        why = f": {problems[0]}" if problems else ""
        raise SessionsError(f"{path}: no usable session ({len(raw)} rows, {len(problems)} skipped{why})")
    return SessionFile(path, fmt, len(raw), tuple(kept), tuple(problems))


_FILES: dict[tuple[str, int, int], SessionFile] = {}


def load_sessions(path: Path | str) -> SessionFile:
    """`read_sessions`, cached by the file's path, modification time and size."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise SessionsError(f"cannot read sessions file {p}: {exc.strerror or exc}") from None
    key = (str(p.resolve()), st.st_mtime_ns, st.st_size)
    if key not in _FILES:
        _FILES.clear()
        _FILES[key] = read_sessions(p)
    return _FILES[key]


def resolve_sessions(config: Config) -> Config:
    """The configuration of a sessions replay: `fleet.n_evs` = the file's stations, the epoch = the local
    midnight of `fleet.sessions_start` (or of the file's first day). The identity for the commute fleet."""
    f = config.fleet
    if f.source != "sessions":
        return config
    assert f.sessions_file is not None
    sessions = load_sessions(f.sessions_file)
    zone = ZoneInfo(config.time.timezone)
    start = f.sessions_start or sessions.first_day(zone).date()
    epoch = datetime.combine(start, time(0, 0), tzinfo=zone)
    data = config.model_dump(mode="json")
    data["fleet"]["n_evs"] = len(sessions.stations)
    data["fleet"]["sessions_start"] = start.isoformat()
    data["time"]["epoch"] = epoch.isoformat()
    resolved = parse_config(data)
    if config.pv.plant_kwp is None:  # the plant sized to the site's demand (docs/design.md §9.7)
        from common.model.dayahead import site_plant_kwp

        history = build_replay(resolved).history
        assert history is not None
        data["pv"]["plant_kwp"] = site_plant_kwp(resolved, history)
        resolved = parse_config(data)
    return resolved


@dataclass(frozen=True)
class ReplayParams:
    """What the simulator side reads of a replay (as `EVParams` of the commute): its expected energy."""

    n: int
    daily_kwh: np.ndarray  # declared requests of the sessions arriving on each local day from the epoch

    def day_kwh(self, day: int) -> float:
        return float(self.daily_kwh[day]) if 0 <= day < self.daily_kwh.size else 0.0

    @property
    def expected_daily_kwh(self) -> float:
        """The mean of the replayed days' declared requests (a label; the references carry each day's own)."""
        return float(self.daily_kwh.mean()) if self.daily_kwh.size else 0.0


@dataclass(frozen=True)
class Replay:
    """The sessions of a configuration on the simulation grid: one entry per session, sorted by slot and time.

    Minutes are simulated minutes from the epoch; `declared_min` is what the aggregator is told,
    `depart_min` when the EV really leaves. `history` is every session of the file (those before the
    epoch too), for what a site knows of its past: the day-ahead curve, the PV plant, the driver model.
    """

    stations: list[str]
    session_id: list[str]
    slot: np.ndarray
    arrive_min: np.ndarray
    depart_min: np.ndarray
    declared_min: np.ndarray
    request_kwh: np.ndarray
    real_delivered_kwh: np.ndarray  # what the real site delivered (comparison only)
    assumed: np.ndarray  # bool: no user input (the site's defaults)
    max_kw: np.ndarray  # per slot
    params: ReplayParams
    first: np.ndarray = field(repr=False)  # per slot: index of its first session
    end: np.ndarray = field(repr=False)  # per slot: one past its last
    user_id: list[str | None] = field(default_factory=list, repr=False)  # per session: the driver, where known
    history: SessionTable | None = field(default=None, repr=False)

    @property
    def n_sessions(self) -> int:
        return int(self.slot.size)

    def days(self, config: Config) -> int:
        """Local days from the epoch until the last session has left."""
        if not self.n_sessions:
            return 0
        cal = config.time.calendar()
        return cal.day_of_min(float(self.depart_min.max())) + 1


_REPLAYS: dict[str, Replay] = {}


def build_replay(config: Config) -> Replay:
    """The replay of `config` (source 'sessions', resolved by `resolve_sessions`); cached per configuration."""
    key = config.model_dump_json()
    if key not in _REPLAYS:
        if len(_REPLAYS) > 8:
            _REPLAYS.clear()
        _REPLAYS[key] = _build_replay(config)
    return _REPLAYS[key]


def _build_replay(config: Config) -> Replay:
    f = config.fleet
    if f.source != "sessions" or f.sessions_file is None:
        raise ValueError("not a sessions configuration")
    sessions = load_sessions(f.sessions_file)
    stations = sessions.stations
    if f.n_evs != len(stations):
        raise ConfigError(f"fleet.n_evs is {f.n_evs} but {f.sessions_file} has {len(stations)} stations: "
                          "a sessions replay has one EV slot per station (resolve_sessions)")
    unknown = sorted(set(f.station_power_kw) - set(stations))
    if unknown:
        raise ConfigError(f"fleet.station_power_kw: station {unknown[0]!r} is not in {f.sessions_file}")
    cal = config.time.calendar()
    step = config.time.sim_step_min
    epoch_s = cal.epoch_s
    slot_of = {s: i for i, s in enumerate(stations)}
    default_stay = config.site.default_stay_h * 60.0
    max_kw = np.array([f.station_power_kw.get(s, f.charge_power_kw) for s in stations], dtype=np.float64)

    def grid(t: datetime) -> int:
        return math.floor((t.timestamp() - epoch_s) / 60.0 / step + 0.5) * step

    rows: list[tuple] = []
    past: list[tuple] = []  # (record index, history row) of the sessions before the epoch
    last_dep: dict[int, int] = {}
    for j, r in enumerate(sessions.records):  # sorted by station, then arrival
        arrive = grid(r.arrival)
        slot = slot_of[r.station_id]
        assumed = r.requested_kwh is None or r.declared_departure is None
        request = r.requested_kwh if r.requested_kwh is not None else f.sessions_default_kwh
        if arrive < 0:  # before the replay starts: history only
            depart = max(grid(r.departure), arrive + step)
            declared = (grid(r.declared_departure) if r.declared_departure is not None
                        else arrive + round(default_stay / step) * step)
            past.append((j, (slot, arrive, depart, max(declared, arrive + step), request, r.delivered_kwh, assumed)))
            continue
        # A car that plugs in when the last one leaves is a new stay only if a status shows the station free between
        # them: one step at least (a real swap takes time; the grid can round it away).
        arrive = max(arrive, last_dep.get(slot, arrive - step) + step)
        depart = max(grid(r.departure), arrive + step)
        declared = (grid(r.declared_departure) if r.declared_departure is not None
                    else arrive + round(default_stay / step) * step)
        declared = max(declared, arrive + step)
        last_dep[slot] = depart
        rows.append((slot, arrive, depart, declared, request, r.delivered_kwh, assumed, r.session_id, j))
    n = len(stations)
    cols = list(zip(*rows, strict=True)) if rows else [()] * 9
    slot = np.asarray(cols[0], dtype=np.int64)
    arrive_min = np.asarray(cols[1], dtype=np.int64)
    request = np.asarray(cols[4], dtype=np.float64)
    first = np.searchsorted(slot, np.arange(n), side="left")
    end = np.searchsorted(slot, np.arange(n), side="right")
    n_days = cal.day_of_min(float(arrive_min.max())) + 1 if arrive_min.size else 0
    day = np.array([cal.day_of_min(float(m)) for m in arrive_min], dtype=np.int64)
    daily = np.bincount(day, weights=request, minlength=n_days) if n_days else np.zeros(0)
    records = sessions.records
    both = [(j, (sl, a, dep, dec, req, got, asm)) for sl, a, dep, dec, req, got, asm, _, j in rows] + past
    both.sort(key=lambda x: x[0])  # file order: by station, then arrival
    hist = list(zip(*[h for _, h in both], strict=True)) if both else [()] * 7
    history = SessionTable(
        station_id=[records[j].station_id for j, _ in both], user_id=[records[j].user_id for j, _ in both],
        slot=np.asarray(hist[0], dtype=np.int64), arrive_min=np.asarray(hist[1], dtype=np.int64),
        depart_min=np.asarray(hist[2], dtype=np.int64), declared_min=np.asarray(hist[3], dtype=np.int64),
        request_kwh=np.asarray(hist[4], dtype=np.float64), assumed=np.asarray(hist[6], dtype=bool),
        max_kw=max_kw[np.asarray(hist[0], dtype=np.int64)], real_delivered_kwh=np.asarray(hist[5], dtype=np.float64),
        replayed=np.asarray(hist[1], dtype=np.int64) >= 0,
    )
    return Replay(
        stations=stations, session_id=list(cols[7]), slot=slot, arrive_min=arrive_min,
        depart_min=np.asarray(cols[2], dtype=np.int64), declared_min=np.asarray(cols[3], dtype=np.int64),
        request_kwh=request, real_delivered_kwh=np.asarray(cols[5], dtype=np.float64),
        assumed=np.asarray(cols[6], dtype=bool), max_kw=max_kw, params=ReplayParams(n, daily), first=first, end=end,
        user_id=[records[j].user_id for j in cols[8]], history=history,
    )


class SessionFleet:
    """The replay as the simulated fleet: the same calls as `Fleet`, one slot per station (docs/design.md §9.6).

    Hidden truth: the real departures. Reported: plugged, the declared departure, the energy still
    requested (as the need and the room), the station's power. A departure below the request is the
    controller's miss when the driver left at or after the declared time, the driver's early leave
    when before (`Departures.left_early`), as the aggregator measures them (§9.2).
    """

    def __init__(self, config: Config, replay: Replay | None = None) -> None:
        self.config = config
        self.replay = replay if replay is not None else build_replay(config)
        self.params = self.replay.params
        self.n = len(self.replay.stations)
        self.dt_h = config.time.sim_step_min / 60.0
        self.capacity = float(self.replay.request_kwh.max()) if self.replay.n_sessions else 0.0
        self.power = config.fleet.charge_power_kw
        self.calendar = config.time.calendar()
        self._min_power, self._modulating = np.zeros(self.n), np.zeros(self.n, dtype=bool)
        for a in (self._min_power, self._modulating):
            a.flags.writeable = False
        self._named = any(u is not None for u in self.replay.user_id)  # the file names its drivers (ACN's userID)
        self.reset()

    @property
    def max_power_kw(self) -> np.ndarray:
        return self.replay.max_kw

    @property
    def min_power_kw(self) -> np.ndarray:
        return self._min_power

    @property
    def modulating(self) -> np.ndarray:
        return self._modulating

    def reset(self) -> None:
        r = self.replay
        self.now = 0
        self.next = r.first.copy()  # per slot: the next session to arrive
        self.current = np.full(self.n, -1, dtype=np.int64)  # per slot: the session plugged in, or -1
        self.remaining = np.zeros(self.n)  # energy the current session still takes (its request left)
        self.departure = np.zeros(self.n)  # declared departure of the slot's last session
        self.left_need_kwh = np.zeros(self.n)
        self.power_kw = np.zeros(self.n)
        self.location = np.full(self.n, WORK, dtype=np.int8)  # every station is the workplace's
        self.delivered_kwh = np.zeros(r.n_sessions)  # per session, in this run
        self.left_min = np.full(r.n_sessions, -1, dtype=np.int64)  # when it left (-1: not yet)
        self._next_event = 0  # no session leaves or arrives before this minute (`advance_events`)
        self._drivers: list[str | None] | None = None  # the report's driver ids while nobody plugs in or leaves

    @property
    def plugged(self) -> np.ndarray:
        return self.current >= 0

    @property
    def soc(self) -> np.ndarray:
        """Unknown (no battery in the data): NaN, as a station that cannot read it."""
        return np.full(self.n, np.nan)

    def advance_events(self) -> tuple[Departures, np.ndarray]:
        r, t = self.replay, self.now
        if not r.n_sessions or t < self._next_event:  # nothing happens now (most steps)
            return NO_DEPARTURES, np.zeros(self.n, dtype=bool)
        self._drivers = None
        cur = self.current
        leave = (cur >= 0) & (r.depart_min[np.maximum(cur, 0)] <= t)
        short = np.where(leave, self.remaining, 0.0)
        lacked = leave & (short > ENERGY_EPS_KWH)
        early = lacked & (t < r.declared_min[np.maximum(cur, 0)])
        missed = lacked & ~early
        self.left_need_kwh[leave] = np.where(lacked[leave], short[leave], 0.0)
        self.left_min[cur[leave]] = t
        cur[leave] = -1
        self.remaining[leave] = 0.0
        nxt = self.next
        arrive = (nxt < r.end) & (r.arrive_min[np.minimum(nxt, r.n_sessions - 1)] <= t) & (cur < 0)
        if arrive.any():
            s = nxt[arrive]
            cur[arrive] = s
            self.remaining[arrive] = r.request_kwh[s]
            self.departure[arrive] = r.declared_min[s]
            nxt[arrive] += 1
        # The next minute anything can happen: a plugged session's departure, or a free slot's next arrival (a
        # taken slot's next one waits for the departure, itself an event).
        plugged = cur >= 0
        waiting = ~plugged & (nxt < r.end)
        soonest = [r.depart_min[cur[plugged]], r.arrive_min[nxt[waiting]]]
        self._next_event = min((int(a.min()) for a in soonest if a.size), default=np.iinfo(np.int64).max)
        departed = Departures(int(leave.sum()), int(missed.sum()), float(short[missed].sum()),
                              int(early.sum()), float(short[early].sum()))
        return departed, arrive

    def report(self) -> Report:
        plugged = self.plugged
        left = np.where(plugged, self.remaining, 0.0)
        left[left < ENERGY_EPS_KWH] = 0.0
        needed = np.where(plugged, left, self.left_need_kwh)
        drivers = None
        if self._named:  # the file names its drivers (ACN's userID): the same list until someone comes or goes
            if self._drivers is None:
                users = self.replay.user_id
                self._drivers = [users[c] if c >= 0 else None for c in self.current.tolist()]
            drivers = self._drivers
        return Report(plugged=plugged, departure_min=self.departure.astype(np.float64), energy_needed_kwh=needed,
                      energy_to_full_kwh=left.copy(), max_power_kw=self.replay.max_kw, soc=self.soc,
                      min_power_kw=self.min_power_kw, modulating=self.modulating, station_id=self.replay.stations,
                      driver_id=drivers)

    def charge(self, on: np.ndarray, limit_kw: np.ndarray | None = None) -> float:
        """One simulation step for the plugged EVs in `on`, at their station's power, up to what they requested."""
        on = on & self.plugged
        energy = np.where(on, np.minimum(self.replay.max_kw * self.dt_h, self.remaining), 0.0)
        energy[energy < ENERGY_EPS_KWH] = 0.0
        self.remaining -= energy
        charged = energy > 0
        self.delivered_kwh[self.current[charged]] += energy[charged]  # one session per slot
        self.power_kw = energy / self.dt_h
        return float(self.power_kw.sum())

    def tick(self) -> None:
        self.now += self.config.time.sim_step_min


def make_fleet(config: Config) -> Fleet | SessionFleet:
    """The simulated fleet `fleet.source` names: the commute model or a sessions replay."""
    if config.fleet.source == "sessions":
        return SessionFleet(config)
    return Fleet(config)



# -- what real drivers got (docs/design.md §9.6) ------------------------------------------------------------


@dataclass(frozen=True)
class Outcomes:
    """Per session that left in a window: what it asked, got, could have got, and whose the shortfall is.

    `reach_kwh`: the most full power at its station could give it over its real stay (capped at the request).
    The shortfall (request − delivered) of a driver who left before the declared departure is **left early**
    (the driver's doing); otherwise the part within reach is the **controller**'s (a feasible stay left
    short) and the rest **unreachable** (a request beyond the station over the whole stay).
    """

    index: np.ndarray  # into the replay's sessions
    requested_kwh: np.ndarray
    delivered_kwh: np.ndarray
    reach_kwh: np.ndarray
    left_early: np.ndarray  # bool: left before the declared departure
    overstay: np.ndarray  # bool: left after it
    left_early_kwh: np.ndarray
    controller_kwh: np.ndarray
    unreachable_kwh: np.ndarray

    @property
    def shortfall_kwh(self) -> np.ndarray:
        return self.left_early_kwh + self.controller_kwh + self.unreachable_kwh


def outcomes(replay: Replay, delivered_kwh: np.ndarray, step_min: int, from_min: float = 0.0,
             to_min: float = math.inf) -> Outcomes:
    """The sessions that really left in [from_min, to_min), given what each was delivered (per replay session)."""
    r = replay
    idx = np.flatnonzero((r.depart_min >= from_min) & (r.depart_min < to_min))
    req, got = r.request_kwh[idx], np.asarray(delivered_kwh, dtype=np.float64)[idx]
    steps = (r.depart_min[idx] - r.arrive_min[idx]) // step_min
    reach = np.minimum(req, r.max_kw[r.slot[idx]] * step_min / 60.0 * steps)
    early = r.depart_min[idx] < r.declared_min[idx]
    over = r.depart_min[idx] > r.declared_min[idx]

    def clean(x: np.ndarray) -> np.ndarray:
        return np.where(x > ENERGY_EPS_KWH, x, 0.0)

    return Outcomes(idx, req, got, reach, early, over, clean(np.where(early, req - got, 0.0)),
                    clean(np.where(early, 0.0, reach - got)), clean(np.where(early, 0.0, req - reach)))


def drivers_summary(replay: Replay, o: Outcomes, step_min: int) -> dict:
    """The real-driver figures of `o` (JSON-ready): energy delivered against requested, the shortfall split
    into left early / controller / unreachable, overstays, and the sessions on the site's defaults."""
    r = replay
    req, got = float(o.requested_kwh.sum()), float(o.delivered_kwh.sum())
    late_h = (r.depart_min[o.index] - r.declared_min[o.index]) / 60.0
    share = np.divide(o.delivered_kwh, o.requested_kwh, out=np.ones_like(o.requested_kwh),
                      where=o.requested_kwh > 0)
    return {
        "sessions": int(o.index.size),
        "assumed": int(np.count_nonzero(r.assumed[o.index])),
        "requested_kwh": req,
        "delivered_kwh": got,
        "delivered_share": got / req if req > 0 else None,
        "mean_session_share": float(share.mean()) if share.size else None,
        "served": int(np.count_nonzero(o.shortfall_kwh <= ENERGY_EPS_KWH)),
        "real_site_delivered_kwh": float(r.real_delivered_kwh[o.index].sum()),
        "shortfall_kwh": float(o.shortfall_kwh.sum()),
        "left_early": int(np.count_nonzero(o.left_early_kwh > 0)),
        "left_early_kwh": float(o.left_early_kwh.sum()),
        "controller": int(np.count_nonzero(o.controller_kwh > 0)),
        "controller_kwh": float(o.controller_kwh.sum()),
        "unreachable": int(np.count_nonzero(o.unreachable_kwh > 0)),
        "unreachable_kwh": float(o.unreachable_kwh.sum()),
        "overstays": int(np.count_nonzero(o.overstay)),
        "overstay_h_mean": float(late_h[o.overstay].mean()) if o.overstay.any() else None,
        "drivers_left_early": int(np.count_nonzero(o.left_early)),
    }
