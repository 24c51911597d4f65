"""`evfleet up --sites N --routers M`: a router mesh and several sites, each equal to its own single-site run
(issue 16 part 1), and the sites file's one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from common.control.registry import make_policy
from common.model.config import Case, ConfigError, load_config
from common.sim.results import write_summary, write_trace
from common.sim.simulator import simulate
from services.mesh import load_sites_file, plan_mesh
from services.runner import UpOptions

SITES = """
routers = 2
[[sites]]
name = "north"
case = "load"
evs = 24
seed = 1
[[sites]]
name = "south"
case = "pv"
evs = 10
seed = 2
failover = true
[[sites]]
name = "east"
case = "ramp"
evs = 20
seed = 3
policy = "mpc"
settings = { site = { max_kw = 12.0 } }
"""


def _evfleet(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services", *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_three_sites_over_two_routers_each_equal_their_single_site_run(tmp_path):
    (tmp_path / "sites.toml").write_text(SITES)
    out = tmp_path / "mesh"
    proc = _evfleet("up", "--sites", "3", "--routers", "2", "--sites-file", str(tmp_path / "sites.toml"),
                    "--policy", "greedy", "--days", "1", "--out", str(out))
    assert proc.returncode == 0, proc.stderr + proc.stdout
    logs = {p.name for p in (out / "logs").iterdir()}
    assert logs == {"router-0.log", "router-1.log"}
    assert "meshed with" in (out / "logs" / "router-1.log").read_text()  # router 1 joined router 0
    for name, case, policy in [("north", Case.load, "greedy"), ("south", Case.pv, "greedy"),
                               ("east", Case.ramp, "mpc")]:
        config = load_config(out / name / "config.json")
        ref = simulate(config, make_policy(policy), 1, case)
        write_summary(ref, config, tmp_path / f"{name}.json")
        write_trace(ref, tmp_path / f"{name}.csv")
        assert (out / name / "trace.csv").read_text() == (tmp_path / f"{name}.csv").read_text(), name
        assert (out / name / "summary.json").read_text() == (tmp_path / f"{name}.json").read_text(), name
    east = json.loads((out / "east" / "summary.json").read_text())
    assert east["total"]["capped"] > 0  # the limit bound over the bus too, and equals the in-process count
    assert "capped" not in json.loads((out / "north" / "summary.json").read_text())["total"]
    # Each site in its own key space, on its own router (south lists both).
    agg = (out / "south" / "logs" / "aggregator.log")
    assert agg.exists()
    assert load_config(out / "south" / "config.json").fleet.n_evs == 10


def _opts(tmp_path) -> UpOptions:
    return UpOptions(case=Case.load, policy="greedy", model=None, days=1, speed=0.0, out=tmp_path / "o", seed=5)


def test_sites_without_a_file_are_numbered_and_spread_over_the_routers(tmp_path):
    from common.model.config import Config

    mesh = plan_mesh(_opts(tmp_path), Config(seed=5), 3, None, [7001, 7002])
    assert [(s.name, s.routers, s.config.seed) for s in mesh.sites] == [
        ("site-0", [0], 5), ("site-1", [1], 6), ("site-2", [0], 7)]
    cmds = mesh.commands()
    assert list(cmds)[:2] == ["router-0", "router-1"]
    assert cmds["router-1"][0][-2:] == ["--connect", "tcp/127.0.0.1:7001"]  # meshed with the router before it
    agg = cmds["site-1/aggregator"][0]
    assert agg[agg.index("--connect") + 1] == "tcp/127.0.0.1:7002" and agg.count("--connect") == 1
    assert agg[agg.index("--site") + 1] == "site-1"
    assert cmds["site-1/aggregator"][1] == tmp_path / "o" / "site-1" / "logs" / "aggregator.log"


@pytest.mark.parametrize(("text", "error"), [
    ('[[sites]]\nname = "a"\n[[sites]]\nname = "a"\n', "site 'a' is listed twice"),
    ('[[sites]]\nname = "a b"\n', "sites.0.name"),
    ('[[sites]]\nname = "a"\nmystery = 1\n', "sites.0.mystery"),
    ('routers = 2\n[[sites]]\nname = "a"\nrouter = 3\n', "router 3, but the mesh has 2"),
    ('[[sites]]\nname = "a"\nsettings = { fleet = { n_evs = -1 } }\n', "site 'a': settings: fleet.n_evs"),
    ("sites = 3\n", "sites"),
    ("[[sites]\n", "not valid TOML"),
])
def test_a_bad_sites_file_is_one_line(tmp_path, text, error):
    from common.model.config import Config

    path = tmp_path / "sites.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=error.replace(".", r"\.").replace("(", r"\(")) as exc:
        plan_mesh(_opts(tmp_path), Config(), None, load_sites_file(path), [7001, 7002])
    assert "\n" not in str(exc.value)


def test_the_cli_says_what_is_wrong_in_one_line(tmp_path):
    path = tmp_path / "sites.toml"
    path.write_text('[[sites]]\nname = "a"\n[[sites]]\nname = "b"\n')
    proc = _evfleet("up", "--sites", "3", "--sites-file", str(path), "--policy", "greedy", "--out",
                    str(tmp_path / "o"), timeout=60)
    assert proc.returncode == 2 and "--sites 3: the sites file lists 2" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    proc = _evfleet("up", "--sites", "2", "--stations", "ocpp", "--policy", "greedy", "--out", str(tmp_path / "o"),
                    timeout=60)
    assert proc.returncode == 2 and "--stations sim" in proc.stderr
