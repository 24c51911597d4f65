"""The in-process simulator: trace, summaries, determinism, the observation boundary, the CLI."""

from __future__ import annotations

import csv
import filecmp
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.control.observation import FleetView
from common.control.registry import make_policy
from common.control.state import build_state, fleet_sets
from common.model.config import Case, Config
from common.model.fleet import TO_HOME, Fleet
from common.model.station_report import Report
from common.sim.records import TRACE_COLUMNS
from common.sim.simulator import FleetSim, simulate

BASELINES = ["uncontrolled", "latest", "random", "greedy"]


@pytest.mark.parametrize("policy", BASELINES)
def test_actions_stay_feasible_and_trace_is_consistent(policy) -> None:
    cfg = Config(seed=3)
    r = simulate(cfg, make_policy(policy), 2, Case.pv)
    t = r.trace
    assert set(TRACE_COLUMNS) <= set(t) and t["day"].size == 2 * 144
    assert np.all(t["n_min"] <= t["action"]) and np.all(t["action"] <= t["n_max"])
    assert np.all(t["n_max"][0::2] <= t["n_plugged"][0::2]) and np.all(t["n_plugged"] <= 100)
    # actions are held over the two simulation steps of a control step
    assert np.array_equal(t["action"][0::2], t["action"][1::2])
    assert np.all(t["n_charging"] <= 100) and np.all(t["fleet_kw"] <= 5.0 * t["n_charging"] + 1e-9)
    assert np.all(t["forced"] <= t["n_charging"])
    for d in r.days:
        day = t["day"] == d.day
        assert d.reward == pytest.approx(t["reward"][day].sum())
        assert d.energy_kwh == pytest.approx(t["fleet_kw"][day].sum() / 6)
        assert d.forced == t["forced"][day].sum()
        assert d.deadline_misses == 0
    if policy == "uncontrolled":
        assert np.all(t["action"] == t["n_max"])
    if policy == "latest":
        assert np.all(t["action"] == t["n_min"])


def test_pv_rewards_and_utilisation() -> None:
    r = simulate(Config(seed=3), make_policy("greedy"), 2, Case.pv)
    t = r.trace
    np.testing.assert_allclose(t["reward"], np.minimum(t["signal_kw"], t["fleet_kw"]))
    for d in r.days:
        assert 0 <= d.pv_utilisation <= 1 and d.pv_used_kwh <= d.pv_kwh
        assert d.weather_class in (1, 2, 3) and d.forecast_class in (1, 2, 3)


def test_tracking_rewards_use_the_reference() -> None:
    sim_ref = FleetSim(Config(seed=3), Case.ramp).reference
    r = simulate(Config(seed=3), make_policy("greedy"), 2, Case.ramp)
    np.testing.assert_allclose(r.trace["signal_kw"], np.tile(sim_ref, 2))
    np.testing.assert_allclose(r.trace["reward"], -((r.trace["signal_kw"] - r.trace["fleet_kw"]) ** 2))


def test_greedy_beats_the_simple_baselines() -> None:
    # Not a learning claim, a sanity check of the model: one-step foresight must pay.
    for case in (Case.load, Case.pv):
        rewards = {p: sum(d.reward for d in simulate(Config(seed=8), make_policy(p), 3, case).days[1:])
                   for p in BASELINES}
        assert rewards["greedy"] > max(rewards["uncontrolled"], rewards["latest"], rewards["random"])


@pytest.mark.parametrize("case", list(Case))
def test_same_seed_same_trajectory_other_seed_other(case) -> None:
    a = simulate(Config(seed=5), make_policy("random"), 2, case)
    b = simulate(Config(seed=5), make_policy("random"), 2, case)
    c = simulate(Config(seed=6), make_policy("random"), 2, case)
    for col in TRACE_COLUMNS:
        np.testing.assert_array_equal(a.trace[col], b.trace[col])
    assert not np.array_equal(a.trace["action"], c.trace["action"])


def test_state_is_built_from_the_observation_not_the_truth() -> None:
    # On the road an EV reports nothing: the view keeps its last plugged report, and the state's T (time to
    # full of every known EV) counts it. In the evening the drivers going home left work short of full, so the
    # view and the truth (no reading: 0) differ there, and a state read from the truth would lose their T.
    cfg = Config(seed=2).with_fleet_size(30)
    sim = FleetSim(cfg, Case.load)
    pol = make_policy("latest")  # charge as little as allowed: work ends with room left in the batteries
    d = sim.reset()
    for _ in range(72):  # until someone drives home with room left (the first day's evening)
        d, _, _ = sim.step(pol.act(d))
        driving = np.flatnonzero((sim.fleet.location == TO_HOME) & (sim.view.energy_to_full_kwh > 0.5))
        if driving.size:
            break
    assert driving.size, "nobody drove home with room left in the view"
    truth = sim.fleet.report()
    assert not sim.view.plugged[driving].any() and not truth.plugged[driving].any()
    assert np.all(truth.energy_to_full_kwh[driving] == 0)  # the truth has no reading
    seen = FleetView(cfg.fleet.n_evs)
    seen.apply(truth)  # what a state built from the truth would see

    def t_full(view: FleetView) -> float:
        return build_state(view, fleet_sets(view, d.now_min, cfg), cfg, Case.load)[3]

    assert d.select(("T",))[0] == t_full(sim.view)
    assert t_full(seen) < t_full(sim.view)  # the drivers' stale room is in T from the view only
    # the state's sets use the view only: nobody on the road can charge
    assert not fleet_sets(sim.view, d.now_min, cfg).can_charge[driving].any()


def test_fleet_view_keeps_last_energies_of_unplugged_evs() -> None:
    view = FleetView(3)
    one = np.ones(3)
    view.apply(Report(np.array([True, True, True]), one * 100, one * 2, one * 3, one * 5, one))
    view.apply(Report(np.array([False, True]), np.array([0.0, 200]), np.array([0.0, 1]),
                      np.array([0.0, 1.5]), np.array([0.0, 5]), np.ones(2)), idx=np.array([0, 2]))
    assert view.plugged.tolist() == [False, True, True]
    assert view.energy_to_full_kwh.tolist() == [3.0, 3.0, 1.5]
    assert view.departure_min.tolist() == [100.0, 100.0, 200.0]


def test_ten_thousand_evs_run() -> None:
    cfg = Config(seed=1).with_fleet_size(10_000)
    r = simulate(cfg, make_policy("greedy"), 1, Case.load)
    d = r.days[0]
    assert d.departures == 20_000 and d.deadline_misses == 0
    assert r.expected_daily_kwh == pytest.approx(10_000 * 2 * 3.0, rel=0.02)


def test_fleet_accepts_a_given_fleet() -> None:
    cfg = Config(seed=1).with_fleet_size(5)
    fleet = Fleet(cfg)
    assert FleetSim(cfg, fleet=fleet).fleet is fleet


def _evfleet(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services", *args], capture_output=True, text=True, timeout=300)


def test_cli_simulate_writes_files_and_is_byte_identical(tmp_path: Path, cli) -> None:
    runs = []  # two processes of their own: what a fresh interpreter (another hash seed) writes is the same
    for name in ("a", "b"):
        out = tmp_path / name
        r = _evfleet("simulate", "--case", "pv", "--policy", "greedy", "--days", "3", "--seed", "1",
                     "--out", str(out))
        assert r.returncode == 0, r.stderr
        assert "pv case under greedy" in r.stdout
        runs.append(out)
    a, b = runs
    for f in ("summary.json", "trace.csv", "power_last_day.png"):
        assert (a / f).stat().st_size > 0
    assert filecmp.cmp(a / "summary.json", b / "summary.json", shallow=False)
    assert filecmp.cmp(a / "trace.csv", b / "trace.csv", shallow=False)
    summary = json.loads((a / "summary.json").read_text())
    assert summary["case"] == "pv" and summary["seed"] == 1 and len(summary["per_day"]) == 3
    assert summary["total"]["deadline_misses"] == 0
    with (a / "trace.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * 144 and "pv_kw" in rows[0]
    other = cli("simulate", "--case", "pv", "--days", "3", "--seed", "2", "--out", tmp_path / "c")  # in process
    assert other.code == 0, other.err
    assert not filecmp.cmp(a / "summary.json", tmp_path / "c" / "summary.json", shallow=False)


def test_cli_calibrate(tmp_path: Path) -> None:
    r = _evfleet("calibrate", "--days", "3", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    report = json.loads((tmp_path / "calibration.json").read_text())
    assert report and (tmp_path / "calibration.png").stat().st_size > 0
    assert "Caltech" in r.stdout
