"""A replayed site whose drivers have habits a driver model can learn (docs/design.md §9.7).

Stations `CA-2xx` are used by early leavers: they declare a long stay and leave hours before it; the rest by
punctual drivers. Weekdays are busy, weekends quiet. Every driver asks for about what a few hours at 5 kW give.
"""

from __future__ import annotations

from datetime import datetime, timedelta

import numpy as np

from common.model.config import Config, parse_config
from common.model.sessions import resolve_sessions
from tests.sessions_data import LA, Gen, write_csv

START = datetime(2020, 5, 4, tzinfo=LA)  # a Monday


def habits(days: int = 21, stations: int = 10, seed: int = 3, start: datetime = START) -> list[Gen]:
    rng = np.random.default_rng(seed)
    out = []
    for d in range(days):
        day = start + timedelta(days=d)
        weekend = day.weekday() >= 5
        for s in range(stations):
            if weekend and s % 3:
                continue
            early = s % 2 == 0
            t = day.replace(hour=8) + timedelta(minutes=int(rng.integers(0, 90)))
            declared = t + timedelta(hours=8, minutes=int(rng.integers(-30, 30)))
            stay = timedelta(hours=float(rng.uniform(2.0, 3.5))) if early else declared - t + timedelta(
                minutes=int(rng.integers(0, 40)))
            req = round(float(rng.uniform(8, 16)), 2)
            station = f"CA-{200 + s}" if early else f"CA-{100 + s}"
            # What the car really took: an early leaver left with part of it (the rule "the request" is wrong there).
            taken = round(min(req, 0.8 * 5.0 * stay.total_seconds() / 3600), 3)
            out.append(Gen(f"h{d}-{s}", station, t, t + stay, req, declared, taken))
    return out


def habits_config(tmp_path, start: str | None = None, **sections) -> Config:
    path = write_csv(tmp_path / "habits.csv.gz", habits())
    fleet = {"source": "sessions", "sessions_file": str(path), **({"sessions_start": start} if start else {}),
             **sections.pop("fleet", {})}
    data = {"fleet": fleet, **sections}
    return resolve_sessions(parse_config(data))


def greedy_week(cfg: Config, drivers=None) -> tuple[dict, int]:
    """Seven days of greedy on the replay of `cfg` (planning with `drivers` when given): its real-driver figures
    and its deadline misses."""
    from common.control.registry import make_policy
    from common.model.config import Case
    from common.model.sessions import SessionFleet
    from common.sim.simulator import FleetSim, control_steps
    from common.yardstick.sessions import fleet_drivers

    fleet = SessionFleet(cfg)
    sim = FleetSim(cfg, Case.load, fleet, drivers)
    policy = make_policy("greedy")
    policy.reset(cfg, Case.load)
    d = sim.reset()
    for _ in range(control_steps(cfg, 7)):
        d, _, _ = sim.step(policy.act(d))
    return fleet_drivers(fleet, cfg, 0, 7), sum(s.deadline_misses for s in sim.days)
