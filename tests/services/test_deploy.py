"""The mesh deployment (issue 16 part 8): the compose profile's commands are valid `evfleet` calls, and the
routers' JSON5 files are configurations zenoh takes — the Python router runs one and a client meets it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import typer
import yaml
import zenoh

from common.wire.bus import BusConfig, free_port, open_session
from services.cli import app

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def _compose() -> dict:
    return yaml.safe_load((DEPLOY / "docker-compose.mesh.yml").read_text(encoding="utf-8"))


def test_every_service_is_in_the_mesh_profile_and_every_evfleet_command_parses():
    services = _compose()["services"]
    assert {"zenohd-a", "zenohd-b"} <= set(services)
    group = typer.main.get_command(app)
    for name, svc in services.items():
        assert svc["profiles"] == ["mesh"], name
        if name.startswith("zenohd"):
            assert svc["image"].startswith("eclipse/zenoh:") and svc["command"][0] == "-c"
            continue
        args = svc["command"]
        group.get_command(None, args[0]).make_context(args[0], list(args[1:]))
        site = svc["environment"].get("EVFLEET_SITE")
        eps = svc["environment"]["EVFLEET_CONNECT"].split(",")
        assert all(e.startswith("tcp/zenohd-") for e in eps)
        if site == "north":
            assert eps == ["tcp/zenohd-a:7447", "tcp/zenohd-b:7447"]  # its home first, then the failover


@pytest.mark.parametrize("name", ["zenohd-a.json5", "zenohd-b.json5"])
def test_the_router_files_are_zenoh_configs(name):
    conf = zenoh.Config.from_file(str(DEPLOY / name))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    connect = json.loads(conf.get_json("connect/endpoints"))
    assert connect == ([] if name == "zenohd-a.json5" else ["tcp/zenohd-a:7447"])


def test_the_python_router_runs_the_first_file():
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = BusConfig(mode="router", connect=(), listen=(ep,), zenoh_config_file=DEPLOY / "zenohd-a.json5")
    with open_session(router), open_session(BusConfig(site="north", connect=(ep,), connect_timeout_ms=5000)) as s:
        assert s.info.routers_zid()
