"""A live site without a bus, for the site-history and learning tests: the simulated stations
(`services.charger_sim.Stations`) report every simulation step of the site's clock, the core applies each
batch as `run_live` does (`admit_live`), decides every control step (`control_live`), and the stations apply
the commands at once; `site.on_step` (a `SiteLog` or `SiteLearning`) records each control step after it."""

from __future__ import annotations

import numpy as np

from common.model.config import Case, Config
from common.sim.simulator import REFERENCE_DAYS_AHEAD, simulated_reference
from common.wire.messages import ChargeCommand, EVStatus, ReferenceSchedule
from services.aggregator.core import AggregatorCore
from services.charger_sim.service import Stations

SESSIONS = "common/model/data/acn_caltech_2020-02-01_2020-05-31.csv.gz"


def sessions_config(start: str = "2020-02-04", **fleet) -> Config:
    from common.model.config import parse_config
    from common.model.sessions import resolve_sessions

    data = Config().model_dump(mode="json")
    data["fleet"] |= {"source": "sessions", "sessions_file": SESSIONS, "sessions_start": start, **fleet}
    return resolve_sessions(parse_config(data))


def _apply(st: Stations, out) -> None:
    for _, c in out.commands:
        st.apply(ChargeCommand(**c._asdict()))


def run_site(config: Config, case: Case, days: int, site, policy, from_step: int = 0,
             stations: Stations | None = None, steps: int | None = None, on_step=None,
             late: bool = False) -> tuple[Stations, AggregatorCore]:
    """Run the site from simulation step `from_step` (a restarted aggregator: `stations` goes on) for `steps` steps
    (default: to the end of `days` days); the stations and the core. `late`: the statuses of a control step's
    instant come just after its decision (the race of a live site)."""
    st = stations if stations is not None else Stations(config)
    core = AggregatorCore(config, case, policy)
    site.attach(core)
    if case is not Case.pv:
        start, step_s, kw = simulated_reference(config, case, 0, days + REFERENCE_DAYS_AHEAD)
        core.on_reference(ReferenceSchedule(seq=1, time=st.clock.step_epoch(0), start=start, step_s=step_s,
                                            values_kw=[float(x) for x in kw]))
    spc = config.time.steps_per_control
    validity = (config.time.control_step_min + config.time.sim_step_min / 2) * 60.0
    total = config.time.calendar().day_start_step(days)
    end = total if steps is None else min(total, from_step + steps)
    seq = 0
    for k in range(from_step, end + 1):
        if k > from_step or stations is not None:
            st.charge()  # the step that ended, under the commands in force
        st.fleet.advance_events()
        now = st.clock.step_epoch(k)
        decide = k % spc == 0 and k < end
        statuses = [EVStatus(**f) for f in st.status_fields(seq)]
        seq += st.n
        if decide and late:
            _apply(st, core.control_live(now, validity))
            site.on_step(core, 0.0, 0.0)
        for msg in statuses:
            core.on_status(msg)
        _apply(st, core.admit_live(now, validity))
        if decide and not late:
            _apply(st, core.control_live(now, validity))
            site.on_step(core, 0.0, 0.0)
        if decide and on_step is not None:
            on_step(core)
    return st, core


def column(db, sql: str, *args) -> np.ndarray:
    return np.array([r[0] for r in db.execute(sql, args)])


def produced_sessions(sessions_csv) -> list[tuple]:
    """(station, arrival, departure, requested kWh, delivered kWh) of the sessions the stations produced (the
    `sessions.csv` of `--sessions-out`), sorted."""
    import csv
    from datetime import datetime

    with open(sessions_csv, newline="") as f:
        return sorted((r["station_id"], datetime.fromisoformat(r["arrival"]).timestamp(),
                       datetime.fromisoformat(r["departure"]).timestamp(), float(r["requested_kwh"]),
                       float(r["delivered_kwh"])) for r in csv.DictReader(f))


def recorded_stays(db_path) -> list:
    """The closed stays of a site history (`services.aggregator.history.StayRow`), by station, then plug-in."""
    from services.aggregator.history import closed_stays, connect

    db = connect(db_path, create=False)
    try:
        return closed_stays(db)
    finally:
        db.close()


def recorded_sessions(db_path) -> list[tuple]:
    """The same of the stays a site history recorded (what `evfleet history export` writes), sorted."""
    return sorted((s.station_id, s.plugged_s, s.unplugged_s, s.requested_kwh, s.delivered_kwh)
                  for s in recorded_stays(db_path))


def recorded_drivers(db_path) -> list[tuple[float, str | None]]:
    """(plug-in epoch s, driver id) of every stay a site history recorded, sorted."""
    return sorted(((s.plugged_s, s.driver_id) for s in recorded_stays(db_path)), key=lambda r: (r[0], r[1] or ""))


def recorded_outcomes(db_path) -> dict[str, tuple[int, float]]:
    """Per outcome the aggregator gave a stay (served, left_early, deadline_miss): (stays, kWh short)."""
    out: dict[str, tuple[int, float]] = {}
    for s in recorded_stays(db_path):
        n, kwh = out.get(s.outcome, (0, 0.0))
        out[s.outcome] = (n + 1, kwh + s.short_kwh)
    return out


def same_sessions(mine: list[tuple], theirs: list[tuple], stations: bool = True) -> None:
    """`stations` False: the aggregator knows the stations by other ids (the OCPP charge points' of `up --stations
    ocpp`): compared without them."""
    if not stations:
        mine, theirs = sorted(m[1:] for m in mine), sorted(t[1:] for t in theirs)
    assert len(mine) == len(theirs)
    k = 3 if stations else 2
    assert [m[:k] for m in mine] == [t[:k] for t in theirs]
    assert np.allclose([m[k:] for m in mine], [t[k:] for t in theirs], atol=1e-4)
