"""Issue 23 end to end: `aggregator --live --learn` on a sped-up site clock against the simulated stations
replaying recorded sessions (`charger-sim --live`), real processes on a loopback router.

Three local days: a model is refit every night, one night is made bad on purpose (it learns the wrong objective) and the
gate refuses it with its figures, a candidate is promoted and drives, `model rollback` steps back, control
steps are not late while a refit runs (measured), and the exported history replays as the stays the stations
produced. The kill -9 mid-day is `tests/services/test_autonomy_restart.py`.
"""

from __future__ import annotations

import contextlib
import csv
import json
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from datetime import datetime

import msgpack
import numpy as np
import pytest

from common.wire.bus import BusConfig, free_port, open_session
from tests.conftest import kill_all, start_service
from tests.services.site_harness import produced_sessions, same_sessions

pytestmark = [pytest.mark.slow, pytest.mark.paced]

SITE = "auto"
SESSIONS = "common/model/data/acn_caltech_2020-02-01_2020-05-31.csv.gz"
START = "2020-02-25"  # Tue–Thu: on these days greedy leaves room that a night of learning finds
# 20 simulated minutes in 2/9 s: a local day in 16 s. At 7,200× with a 0.03 s settle, a loaded CI machine held
# statuses past the settle: the recorded days differed from run to run and every night's candidate lost to greedy.
SPEED = 5400.0
PERIOD_S = 20 * 60 / SPEED


class Telemetry:
    """Every telemetry of the site, as a plain subscriber gets it."""

    def __init__(self, z) -> None:
        self.items: list[dict] = []
        self._lock = threading.Lock()
        self.sub = z.declare_subscriber(f"evfleet/{SITE}/telemetry", self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.items.append(msgpack.unpackb(sample.payload.to_bytes()))

    def mark(self) -> int:
        with self._lock:
            return len(self.items)

    def wait(self, until, timeout: float, since: int = 0) -> dict:
        """The latest telemetry from the `since`-th on (a `mark`) that meets `until`."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                hit = next((t for t in reversed(self.items[since:]) if until(t)), None)
            if hit is not None:
                return hit
            time.sleep(0.05)
        raise AssertionError(f"no such telemetry in {timeout:g} s; last: {self.items[-1:] if self.items else None}")


def _evfleet(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def _site(ep: str, origin: float, tmp_path) -> list[str]:
    # The curve spread over each stay: on these days a night of learning finds room over greedy on it (on the
    # metered default, 20 trees of 3 days do not); the mechanism under test is the same on either curve.
    config = tmp_path / "site.json"
    config.write_text(json.dumps({"fleet": {"sessions_profile": "stay"}}))
    return ["--site", SITE, "--connect", ep, "--sessions", SESSIONS, "--start", START, "--clock-speed", repr(SPEED),
            "--clock-origin", repr(origin), "--config", str(config)]


SETTLE = ["--settle", "0.05"]  # the aggregator decides once the stations' statuses of the instant are in


def _nights(db_path, n: int, timeout: float) -> list[tuple]:
    """The gate's decisions once `n` nights are written down."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if db_path.exists():
            db = sqlite3.connect(db_path, timeout=30)
            try:
                rows = db.execute("SELECT night, candidate, promoted, reason, figures FROM decisions ORDER BY night, "
                                  "id").fetchall()
            except sqlite3.OperationalError:
                rows = []
            finally:
                db.close()
            if len(rows) >= n:
                return rows
        time.sleep(0.2)
    raise AssertionError(f"fewer than {n} nights written down in {timeout:g} s")


@contextlib.contextmanager
def _bus(tmp_path):
    """A loopback router and a subscriber of the site's telemetry; the processes started meanwhile are killed
    at the end, whatever happened."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    procs: list[subprocess.Popen] = []
    try:
        procs.append(start_service("router", "--listen", ep, log=tmp_path / "router.log"))
        time.sleep(0.5)
        with open_session(BusConfig(site=SITE, connect=(ep,))) as z:
            tel = Telemetry(z)
            try:
                yield ep, procs, tel
            finally:
                tel.sub.undeclare()
    finally:
        kill_all(procs)


def test_three_days_of_a_site_learning_by_itself(tmp_path):
    db_path = tmp_path / "agg" / "site.sqlite"
    with _bus(tmp_path) as (ep, procs, tel):
        origin = time.time() + 8.0  # the site's clock reads the replay's first midnight then
        agg = start_service("aggregator", "--live", "--learn", "--case", "load", "--out", tmp_path / "agg",
                            "--trees", "20", "--iterations", "20", "--bad-night", "1", *SETTLE,
                            *_site(ep, origin, tmp_path),
                            log=tmp_path / "agg.log")
        procs.append(agg)
        sim = start_service("charger-sim", "--live", "--days", "3", "--case", "load", "--sessions-out",
                            tmp_path / "sim", "--stats", tmp_path / "sim.json", *_site(ep, origin, tmp_path),
                            log=tmp_path / "sim.log")
        procs.append(sim)
        assert sim.wait(120) == 0, (tmp_path / "sim.log").read_text()
        nights = _nights(db_path, 3, 60)
        promoted = [r for r in nights if r[2]]
        assert promoted, (tmp_path / "agg.log").read_text()
        last = f"m{promoted[-1][1]}"
        tel.wait(lambda t: t["policy"] == f"fqi {last}", 10)  # the promoted model drives
        mark = tel.mark()  # what follows the rollback: the model rolled back to may have driven before
        rb = _evfleet("model", "rollback", db_path)
        assert rb.returncode == 0, rb.stderr
        back = "greedy" if len(promoted) == 1 else f"m{promoted[-2][1]}"
        assert f"{back} drives again (was {last})" in rb.stdout
        seen = tel.wait(lambda t: t["policy"] == ("greedy" if back == "greedy" else f"fqi {back}"), 10, mark)
        assert seen["learning"]["model"].startswith(f"{back} (rollback from {last}")
        agg.send_signal(signal.SIGTERM)
        assert agg.wait(30) == 130
    log = (tmp_path / "agg.log").read_text()
    # A model was refit every night; the bad one was refused with its figures.
    assert [r[0] for r in nights] == [0, 1, 2], log
    bad = json.loads(nights[1][4])
    assert not nights[1][2] and nights[1][3].startswith("refused:"), nights[1]
    assert min(bad["vs_incumbent"], bad["vs_greedy"]) < 0 and len(bad["per_day"]) == 2
    db = sqlite3.connect(db_path)
    note = db.execute("SELECT note FROM models WHERE id = ?", (nights[1][1],)).fetchone()[0]
    assert note.startswith("the wrong objective")
    good = json.loads(promoted[-1][4])
    assert good["vs_incumbent"] > 0 and good["vs_greedy"] > 0 and good["controller_misses"]["candidate"] == 0
    assert any(t["learning"].get("gate", "").startswith(f"night {promoted[-1][0]}: {last} promoted")
               for t in tel.items)
    # No control step late because of a refit: the steps' timing, with a refit running and without.
    rows = db.execute("SELECT refit, compute_ms, late_ms FROM steps").fetchall()
    during = np.array([r[1:] for r in rows if r[0]])
    without = np.array([r[1:] for r in rows if not r[0]])
    assert len(during) >= 20 and len(without) >= 100
    p99 = {k: np.percentile(v, 99, axis=0) for k, v in (("during", during), ("without", without))}
    figures = (f"control step p99: {p99['during'][0]:.1f} ms during a refit ({len(during)} steps), "
               f"{p99['without'][0]:.1f} ms without ({len(without)}); start p99 {p99['during'][1]:.1f} ms late "
               f"during, {p99['without'][1]:.1f} ms without (latest {during[:, 1].max():.1f}, "
               f"{without[:, 1].max():.1f})")
    print(figures)
    # Measured on a shared machine: a refit may cost a little CPU, never a step's deadline.
    assert p99["during"][0] <= max(2.0 * p99["without"][0], p99["without"][0] + 20.0), figures
    assert p99["during"][1] <= max(2.0 * p99["without"][1], p99["without"][1] + 20.0), figures
    assert p99["during"][1] < 1000.0 * PERIOD_S / 2, figures  # not half a period late
    db.close()
    # The history, exported, is the stays the stations produced ...
    export = tmp_path / "export.csv"
    out = _evfleet("history", "export", db_path, "--out", export)
    assert out.returncode == 0, out.stderr
    with export.open() as f:
        mine = sorted((r["station_id"], datetime.fromisoformat(r["arrival"]).timestamp(),
                       datetime.fromisoformat(r["departure"]).timestamp(), float(r["requested_energy (kWh)"]),
                       float(r["delivered_energy (kWh)"])) for r in csv.DictReader(f))
    theirs = produced_sessions(tmp_path / "sim" / "sessions.csv")
    assert len(theirs) > 50
    same_sessions(mine, theirs)
    # ... and `evaluate --sessions` of it replays those stays: count, energy, departures, per reported day.
    ev = _evfleet("evaluate", "--sessions", export, "--start", START, "--days", "2", "--no-on-off", "--out",
                  tmp_path / "ev", timeout=300)
    assert ev.returncode == 0, ev.stderr
    got = json.loads((tmp_path / "ev" / "results.json").read_text())["drivers"]["greedy"]
    ran = json.loads((tmp_path / "sim" / "sessions.json").read_text())["per_day"][1:3]
    assert got["sessions"] == sum(d["sessions"] for d in ran)
    assert got["requested_kwh"] == pytest.approx(sum(d["requested_kwh"] for d in ran), abs=1e-3)
    assert got["real_site_delivered_kwh"] == pytest.approx(sum(d["delivered_kwh"] for d in ran), abs=1e-3)
    assert got["drivers_left_early"] == sum(d["drivers_left_early"] for d in ran)
    assert got["overstays"] == sum(d["overstays"] for d in ran)
    assert "refit started" in log and "driving: " in log
