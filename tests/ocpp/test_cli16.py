"""`charger-sim --protocol ocpp16`, `up --stations ocpp16` and the options that make stations misbehave: a bad value
exits 2 with one line naming it, before anything starts; `up` hands them to the simulated stations."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.model.config import Case
from services.cli import main
from services.runner import UpOptions, service_commands


@pytest.mark.parametrize(("args", "says"), [
    (["charger-sim", "--protocol", "ocpp2"], "choose zenoh, ocpp, ocpp16"),
    (["charger-sim", "--not-following", "1"], "OCPP stations only"),
    (["charger-sim", "--protocol", "ocpp", "--a-only", "2"], "A-only stations are OCPP 1.6's"),
    (["charger-sim", "--protocol", "ocpp16", "--evs", "4", "--not-following", "3", "--not-drawing", "2"],
     "do not fit 4 EVs"),
    (["charger-sim", "--protocol", "ocpp16", "--a-only", "-1"], "--a-only"),
    (["up", "--stations", "ocpp17", "--policy", "greedy"], "choose sim, ocpp, ocpp16"),
    (["up", "--not-drawing", "1", "--policy", "greedy"], "OCPP stations only"),
    (["up", "--stations", "ocpp16", "--evs", "3", "--a-only", "4", "--policy", "greedy"], "do not fit 3 EVs"),
])
def test_a_bad_value_is_one_line_and_exit_2(args, says, capsys, tmp_path, monkeypatch):
    def started(*_: object, **__: object) -> None:
        raise AssertionError("the bad value was let through: the services were started")

    monkeypatch.setattr("services.cli.service_cmds._bus", started)
    monkeypatch.setattr("services.runner.run_services", started)
    if args[0] == "up":
        args = [*args, "--out", str(tmp_path / "up")]
    with pytest.raises(SystemExit) as exc:
        main(args)
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert exc.value.code == 2 and len(err) == 1 and says in err[0], err


def test_up_hands_the_version_and_the_misfits_to_the_simulated_stations(tmp_path):
    opts = UpOptions(case=Case.load, policy="greedy", model=None, days=1, speed=0.0, out=Path(tmp_path),
                     stations="ocpp16", misfits=(3, 0, 2))
    cmds = service_commands(opts, 7447)
    sim = cmds["charger_sim"]
    assert sim[sim.index("--protocol") + 1] == "ocpp16"
    assert sim[sim.index("--a-only") + 1] == "3" and sim[sim.index("--not-drawing") + 1] == "2"
    assert "--not-following" not in sim and "ocpp_gateway" in cmds


def test_a_replay_from_the_config_file_has_the_gateway_name_the_evs_by_their_evse(tmp_path, monkeypatch):
    """A replay's id tokens are its drivers, so the gateway keys EVs by EVSE: whether the replay comes from
    `--sessions` or only from the config file's `fleet.source`."""
    import json

    from common.model.bundled import CALTECH_SESSIONS

    seen: dict[str, UpOptions] = {}

    def captured(opts: UpOptions, **_: object) -> None:
        seen["opts"] = opts
        raise KeyboardInterrupt  # stop here: `up` reports an interrupt and exits 130

    monkeypatch.setattr("services.runner.run_services", captured)
    cfg = tmp_path / "site.toml"
    cfg.write_text(f'[fleet]\nsource = "sessions"\nsessions_file = "{CALTECH_SESSIONS}"\n'
                   'sessions_start = "2020-03-02"\n')
    with pytest.raises(SystemExit) as exc:
        main(["up", "--config", str(cfg), "--stations", "ocpp", "--policy", "greedy", "--drivers", "none", "--days",
              "1", "--speed", "0", "--out", str(tmp_path / "up")])
    assert exc.value.code == 130
    opts = seen["opts"]
    assert opts.sessions is None and opts.replay
    gateway = tmp_path / "up" / "logs" / "ocpp_gateway.json"
    for replay, ev_id in ((True, "evse"), (False, None)):
        opts.replay = replay
        service_commands(opts, 7447)
        assert json.loads(gateway.read_text()).get("ev_id") == ev_id
