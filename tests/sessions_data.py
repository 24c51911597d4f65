"""Sessions files the tests generate, in both ACN formats (the bundled CSV's and the ACN-Data JSON export)."""

from __future__ import annotations

import csv
import gzip
import io
import json
from dataclasses import dataclass, replace
from datetime import UTC, datetime, timedelta
from email.utils import format_datetime
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np

LA = ZoneInfo("America/Los_Angeles")
HEADER = ["arrival", "departure", "requested_energy (kWh)", "delivered_energy (kWh)", "station_id", "session_id",
          "estimated_departure", "claimed"]


@dataclass(frozen=True)
class Gen:
    """One generated session (local times)."""

    session_id: str
    station: str
    arrival: datetime
    departure: datetime
    requested: float | None  # None: no user input
    declared: datetime | None
    delivered: float
    user: str | None = None  # the driver (ACN's userID), where the file names one


def generate(start: datetime = datetime(2020, 5, 4, tzinfo=LA), days: int = 3, stations: int = 6,
             seed: int = 7) -> list[Gen]:
    """Up to two sessions a station a day, on workplace hours; some without user input."""
    rng = np.random.default_rng(seed)
    out = []
    for d in range(days):
        day = start + timedelta(days=d)
        for s in range(stations):
            t = day.replace(hour=7) + timedelta(minutes=int(rng.integers(0, 180)))
            for k in range(2):
                stay = timedelta(minutes=int(rng.integers(60, 420)))
                dep = t + stay
                if dep.date() != day.date() or dep.hour >= 22:
                    break
                declared = t + stay + timedelta(minutes=int(rng.integers(-90, 90)))
                if declared <= t:
                    declared = t + timedelta(minutes=30)
                claimed = rng.random() > 0.2
                req = round(float(rng.uniform(3, 25)), 2)
                out.append(Gen(f"s{d}-{s}-{k}", f"CA-{100 + s}", t, dep, req if claimed else None,
                               declared if claimed else None, round(min(req, float(rng.uniform(1, 20))), 3)))
                t = dep + timedelta(minutes=int(rng.integers(10, 120)) if s % 3 else 0)  # 0: back to back
    return out


def with_users(sessions: list[Gen], drivers: int = 5) -> list[Gen]:
    """The sessions with drivers' ids (ACN's userID: digits), a few drivers over every station; every seventh
    session names none."""
    return [replace(g, user=None if k % 7 == 6 else f"{(k * 3) % drivers:09d}") for k, g in enumerate(sessions)]


def _iso(t: datetime) -> str:
    return t.isoformat(sep=" ")


def csv_rows(sessions: list[Gen]) -> list[list[str]]:
    rows = []
    for g in sessions:
        claimed = g.requested is not None
        # As the bundled file: an unclaimed session's request and declared departure are the truth filled in.
        rows.append([_iso(g.arrival), _iso(g.departure), str(g.requested if claimed else g.delivered),
                     str(g.delivered), g.station, g.session_id, _iso(g.declared if claimed else g.departure),
                     str(claimed)] + ([g.user or ""] if any(s.user is not None for s in sessions) else []))
    return rows


def write_csv(path: Path, sessions: list[Gen], bad: list[list[str]] = (), gz: bool = True) -> Path:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(HEADER + (["user_id"] if any(g.user is not None for g in sessions) else []))
    for r in csv_rows(sessions):
        w.writerow(r)
    for r in bad:
        w.writerow(r)
    data = buf.getvalue().encode()
    path.write_bytes(gzip.compress(data) if gz else data)
    return path


def json_item(g: Gen) -> dict:
    item = {"_id": g.session_id, "clusterID": "0039", "connectionTime": format_datetime(g.arrival.astimezone(
        UTC), usegmt=True), "disconnectTime": format_datetime(g.departure.astimezone(UTC),
                                                                          usegmt=True),
            "doneChargingTime": None, "kWhDelivered": g.delivered, "sessionID": g.session_id, "siteID": "0002",
            "spaceID": "X", "stationID": g.station, "timezone": "America/Los_Angeles", "userID": g.user,
            "userInputs": None}
    if g.requested is not None:
        item["userInputs"] = [{"WhPerMile": 250, "kWhRequested": g.requested / 2, "milesRequested": 20,
                               "minutesAvailable": 100, "modifiedAt": "Mon, 04 May 2020 07:00:00 GMT",
                               "paymentRequired": True, "requestedDeparture": "Mon, 04 May 2020 09:00:00 GMT",
                               "userID": 1},
                              {"WhPerMile": 250, "kWhRequested": g.requested, "milesRequested": 40,
                               "minutesAvailable": 200, "modifiedAt": "Mon, 04 May 2020 07:05:00 GMT",
                               "paymentRequired": True, "requestedDeparture": format_datetime(
                                   g.declared.astimezone(UTC), usegmt=True), "userID": 1}]
    return item


def write_json(path: Path, sessions: list[Gen], bad: list[object] = ()) -> Path:
    items = [json_item(g) for g in sessions] + list(bad)
    path.write_text(json.dumps({"_meta": {"total": len(items)}, "_items": items}), encoding="utf-8")
    return path
