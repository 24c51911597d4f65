"""No Docker engine here: the compose file parses and every command it names is a valid `evfleet` call."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import typer
import yaml

from services.cli import app

ROOT = Path(__file__).resolve().parents[2]


def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text(encoding="utf-8"))


def test_services_and_explicit_router():
    services = compose()["services"]
    assert set(services) == {"router", "aggregator", "pv_feed", "charger_sim", "monitor"}
    for name, svc in services.items():
        if name == "router":
            assert svc["command"][:2] == ["router", "--listen"]
            continue
        assert svc["environment"]["EVFLEET_CONNECT"] == "tcp/router:7447"  # multicast does not cross networks
        assert svc["depends_on"] == ["router"]


@pytest.mark.parametrize("name", ["router", "aggregator", "pv_feed", "charger_sim", "monitor"])
def test_every_command_is_a_valid_evfleet_invocation(name):
    args = compose()["services"][name]["command"]
    group = typer.main.get_command(app)
    sub = group.get_command(None, args[0])
    assert sub is not None, f"no evfleet command {args[0]!r}"
    sub.make_context(args[0], list(args[1:]))  # parses every option; raises on a bad one


def test_dockerfile_runs_evfleet():
    text = (ROOT / "Dockerfile").read_text()
    assert 'ENTRYPOINT ["evfleet"]' in text and "pip install" in text


def test_up_starts_valid_invocations(tmp_path):
    from common.model.config import Case
    from services.runner import UpOptions, service_commands

    opts = UpOptions(case=Case.pv, policy="greedy", model=None, days=1, speed=0.0, out=tmp_path, seed=1, evs=50)
    group = typer.main.get_command(app)
    cmds = service_commands(opts, 7447)
    assert list(cmds) == ["router", "aggregator", "pv_feed", "charger_sim"]  # the simulator last: it waits
    params = {}
    for name, cmd in cmds.items():
        assert cmd[:3] == [sys.executable, "-m", "services"]
        params[name] = group.get_command(None, cmd[3]).make_context(cmd[3], list(cmd[4:])).params  # parses
    assert params["router"]["listen"] == ["tcp/127.0.0.1:7447"]
    for name in ("aggregator", "pv_feed", "charger_sim"):  # every service on the run's router, site and fleet
        got = params[name]
        assert (got["connect"], got["site"], got["seed"], got["evs"]) == (["tcp/127.0.0.1:7447"], "up", 1, 50), name
    agg, sim = params["aggregator"], params["charger_sim"]
    assert (agg["case"], agg["policy"], agg["model"], agg["out_dir"]) == (Case.pv, "greedy", None, tmp_path)
    assert (sim["case"], sim["days"], sim["speed"], sim["batch"]) == (Case.pv, 1, 0.0, False)


def test_up_learn_starts_valid_invocations(tmp_path):
    from common.model.config import Case
    from services.runner import UpOptions, service_commands

    opts = UpOptions(case=Case.load, policy="random", model=None, days=1, speed=0.0, out=tmp_path, seed=1, evs=50,
                     learn=("extra_trees", 5, 5, 0.95))
    cmds = service_commands(opts, 7447)
    assert "--learn" in cmds["aggregator"] and "--sync-refit" in cmds["aggregator"]
    group = typer.main.get_command(app)
    for cmd in cmds.values():
        args = cmd[3:]
        group.get_command(None, args[0]).make_context(args[0], list(args[1:]))
