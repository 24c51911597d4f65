"""A router of the mesh killed with `kill -9` (issue 16 part 4).

Two sites live on router 0 of a two-router mesh. `alpha` lists both routers (home first): its stations, PV
feed and learning aggregator move to router 1 and keep running. `beta` lists router 0 only: its stations run
on their fail-safe until router 0 is back, then its aggregator picks the lockstep up again. Neither loses
anything from its experience store, and no transition is made up of a control step nobody lived whole.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import threading
import time

import msgpack
import pytest

from common.model.config import Case, Config
from common.wire.bus import BusConfig, free_port, open_session
from services.mesh import SiteEntry, SitesFile, plan_mesh
from services.runner import UpOptions, _local_env, router_command

pytestmark = pytest.mark.slow

SPD, SPC = 144, 2
KILL_AT = 30  # beta's ack of this step kills router 0
DOWN_S = 3.0


def _decisions_lived(steps: set[int], total: int) -> set[tuple[int, int]]:
    """(day, control index) of every control step whose decision and each step up to the next decision (or the
    closing tick) was acked: a transition an aggregator lived whole."""
    out = set()
    for k in range(0, total, SPC):
        if all(j in steps for j in range(k, k + SPC)) and (k + SPC in steps or k + SPC == total):
            out.add((k // SPD, (k % SPD) // SPC))
    return out


def test_a_killed_router_fails_over_the_sites_that_list_another_and_pauses_the_others(tmp_path):
    ports = [free_port(), free_port()]
    base = UpOptions(case=Case.load, policy="random", model=None, days=1, speed=2000.0, out=tmp_path / "mesh",
                     evs=20, learn=("extra_trees", 4, 4, 0.95), ack_timeout_s=2.0, start_timeout_s=300.0, timeout_s=600)
    spec = SitesFile(routers=2, sites=[SiteEntry(name="alpha", seed=1, router=0, failover=True),
                                       SiteEntry(name="beta", seed=2, router=0)])
    mesh = plan_mesh(base, Config(), None, spec, ports)
    assert [s.routers for s in mesh.sites] == [[0, 1], [0]]
    acks: dict[str, list[tuple[float, int, int]]] = {"alpha": [], "beta": []}
    state: dict[str, object] = {}
    killed, restarted = threading.Event(), threading.Event()

    def on_ack(sample) -> None:
        site = str(sample.key_expr).split("/")[1]
        m = msgpack.unpackb(sample.payload.to_bytes())
        acks[site].append((time.monotonic(), m["seq"], m["step"]))
        if site == "beta" and m["step"] == KILL_AT and not killed.is_set():
            killed.set()

    watcher = BusConfig(site="alpha", connect=(mesh.endpoint(1),))  # on the router that stays
    session: dict[str, object] = {}

    def fault(procs: dict[str, subprocess.Popen]) -> None:
        # The routers are up (or coming): watch every site's acks from router 1, then break router 0.
        cm = open_session(watcher)
        z = cm.__enter__()
        session["cm"], session["sub"] = cm, z.declare_subscriber("evfleet/*/clock/ack", on_ack)

        def run() -> None:
            if not killed.wait(120):
                return
            os.kill(procs["router-0"].pid, signal.SIGKILL)
            state["down_at"] = time.monotonic()
            time.sleep(DOWN_S)
            log = (tmp_path / "router-0-again.log").open("w")
            state["again"] = subprocess.Popen(router_command(mesh.endpoint(0)), stdout=log, stderr=subprocess.STDOUT,
                                              stdin=subprocess.DEVNULL, start_new_session=True, env=_local_env())
            state["up_at"] = time.monotonic()
            restarted.set()

        threading.Thread(target=run, daemon=True).start()

    try:
        mesh.run(on_start=fault)
    finally:
        if "cm" in session:
            session["sub"].undeclare()  # type: ignore[attr-defined]
            session["cm"].__exit__(None, None, None)  # type: ignore[attr-defined]
        again = state.get("again")
        if isinstance(again, subprocess.Popen):
            again.kill()
            again.wait()
    assert killed.is_set() and restarted.is_set()
    down_at, up_at = float(state["down_at"]), float(state["up_at"])
    total = SPD

    stats = {s: json.loads((tmp_path / "mesh" / s / "logs" / "charger_sim_stats.json").read_text())
             for s in ("alpha", "beta")}
    for s in ("alpha", "beta"):
        assert stats[s]["steps"] == total
        assert stats[s]["deadline_misses"] == 0 and stats[s]["departures"] > 0  # the fail-safe strands nobody
        assert (tmp_path / "mesh" / s / "summary.json").exists()
    # alpha kept running: acked steps while router 0 was down, and lost at most the steps of the switch.
    during = [k for t, _, k in acks["alpha"] if down_at < t < up_at]
    assert len(during) >= 5, acks["alpha"][-5:]
    # The switch itself costs a few steps (each client finds the other router on its own, 0.3 s a step here).
    assert stats["alpha"]["orphan_steps"] <= 15
    # beta went on its fail-safe while its router was down, and its aggregator took the lockstep up again.
    assert not [k for t, _, k in acks["beta"] if down_at + 0.5 < t < up_at]
    assert stats["beta"]["orphan_steps"] >= 10 and stats["beta"]["orphan_steps"] > 3 * stats["alpha"]["orphan_steps"]
    assert max(k for _, _, k in acks["beta"]) >= total - 1

    for s in ("alpha", "beta"):
        db = sqlite3.connect(tmp_path / "mesh" / s / "site.sqlite")
        rows = db.execute("SELECT day, step FROM transitions WHERE run = ?", (s,)).fetchall()
        db.close()
        stored = {tuple(r) for r in rows}
        assert len(rows) == len(stored)
        lived = _decisions_lived({k for _, _, k in acks[s]}, total)
        assert lived <= stored, sorted(lived - stored)  # nothing lost
        # Nothing made up: a control step over the outage (its ticks unanswered) is no transition.
        assert all(any(k in {a for _, _, a in acks[s]} for k in (2 * i, 2 * i + 1)) for _, i in stored)
    assert len(_decisions_lived({k for _, _, k in acks["beta"]}, total)) < SPD // SPC  # beta did miss some
