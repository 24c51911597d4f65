"""Sessions written in the two formats `common.model.sessions.read_sessions` reads (docs/design.md §9.6).

- **acn-csv**: the bundled Caltech file's columns (`arrival, departure, requested_energy (kWh),
  delivered_energy (kWh), station_id, session_id, estimated_departure, claimed`) and `user_id` where a
  session names its driver; times with their UTC offset, in the site's zone. A session without a user
  input is `claimed` false, its request and declared departure filled in from the truth, as the bundled
  file does (the reader does not read them).
- **acn-json**: the ACN-Data export, `_items` of `connectionTime`, `disconnectTime`, `kWhDelivered`,
  `stationID`, `sessionID`, `userID` and `userInputs` (one input: `kWhRequested`, `requestedDeparture`;
  null without one); times as RFC 1123 in GMT, as the ACN-Data API gives them.

What is written reads back as the same sessions (`tests/services/test_site_history.py`).
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterable
from datetime import UTC
from email.utils import format_datetime
from pathlib import Path

from common.model.sessions import CSV_COLUMNS, SessionRecord

FORMATS = ("acn-csv", "acn-json")


def _iso(t) -> str:
    return t.isoformat(sep=" ")


def _rfc1123(t) -> str:
    return format_datetime(t.astimezone(UTC), usegmt=True)


def sessions_csv(records: Iterable[SessionRecord]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*CSV_COLUMNS, "user_id"])
    for r in records:
        claimed = r.requested_kwh is not None and r.declared_departure is not None
        w.writerow([_iso(r.arrival), _iso(r.departure), repr(r.requested_kwh if claimed else r.delivered_kwh),
                    repr(r.delivered_kwh), r.station_id, r.session_id,
                    _iso(r.declared_departure if claimed else r.departure), str(claimed), r.user_id or ""])
    return buf.getvalue()


def sessions_json(records: Iterable[SessionRecord]) -> str:
    items = []
    for r in records:
        inputs = None
        if r.requested_kwh is not None and r.declared_departure is not None:
            inputs = [{"kWhRequested": r.requested_kwh,
                       "requestedDeparture": _rfc1123(r.declared_departure)}]
        items.append({"sessionID": r.session_id, "stationID": r.station_id,
                      "connectionTime": _rfc1123(r.arrival),
                      "disconnectTime": _rfc1123(r.departure), "kWhDelivered": r.delivered_kwh,
                      "userID": r.user_id, "userInputs": inputs})
    return json.dumps({"_items": items}, indent=1) + "\n"


def write_sessions(path: Path, records: Iterable[SessionRecord], fmt: str = "acn-csv") -> Path:
    """Write `records` to `path` in `fmt` (`FORMATS`), atomically (a reader never sees half a file)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown sessions format {fmt!r}; choose one of {', '.join(FORMATS)}")
    path = Path(path)
    text = sessions_csv(records) if fmt == "acn-csv" else sessions_json(records)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path
