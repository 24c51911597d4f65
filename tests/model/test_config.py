"""Configuration: one model, files in TOML or JSON, errors naming the field."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from common.model.config import Case, Config, ConfigError, load_config, parse_config


def test_defaults_and_round_trip(tmp_path: Path) -> None:
    cfg = Config()
    assert cfg.case is Case.load and cfg.seed == 0
    assert cfg.pv.latitude == 32.58 and cfg.pv.longitude == -116.98
    assert cfg.time.local_epoch().isoformat() == "2020-04-01T00:00:00-07:00"
    f = tmp_path / "c.json"
    f.write_text(json.dumps(cfg.model_dump(mode="json")))
    assert load_config(f) == cfg
    assert load_config(f).digest() == cfg.digest()


def test_toml_overrides_a_subset(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('seed = 4\ncase = "pv"\n[fleet]\nn_evs = 12\n[pv]\nsource = "tmy"\nplant_kwp = 30.0\n')
    cfg = load_config(f)
    assert (cfg.seed, cfg.case, cfg.fleet.n_evs, cfg.pv.source, cfg.pv.plant_size_kwp(12)) == (
        4, Case.pv, 12, "tmy", 30.0)
    assert cfg.fleet.battery_kwh == 16.67  # untouched defaults stay
    assert cfg.digest() != Config().digest()


@pytest.mark.parametrize(
    ("text", "suffix", "needle"),
    [
        ('{"fleet": {"n_evs": 0}}', ".json", "fleet.n_evs"),
        ('{"fleet": {"n_evs": 10, "wheels": 4}}', ".json", "fleet.wheels"),
        ('{"time": {"control_step_min": 25}}', ".json", "control_step_min must be a multiple"),
        ('{"load": {"blocks": [{"start_h": 0, "end_h": 6, "share": 0.5}]}}', ".json", "sum to 1"),
        ('{"pv": {"transitions": [[1, 0, 0], [0, 1, 0], [0.5, 0.6, 0]]}}', ".json", "pv.transitions"),
        ('{"commute": {"work_departure_mean_h": 6}}', ".json", "later than home"),
        ('{"time": {"timezone": "Mars/Olympus"}}', ".json", "unknown time zone"),
        ("seed = -1", ".toml", "seed"),
        ("seed = ", ".toml", "invalid TOML"),
        ("{", ".json", "invalid JSON"),
        ("[1, 2]", ".json", "top level"),
        ("seed: 1", ".yaml", "must end in .toml or .json"),
    ],
)
def test_bad_files_name_what_is_wrong(tmp_path: Path, text: str, suffix: str, needle: str) -> None:
    f = tmp_path / f"bad{suffix}"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(f)
    msg = str(exc.value)
    assert needle in msg and "\n" not in msg


def test_missing_file() -> None:
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config("/nonexistent/evfleet.toml")


def test_parse_config_is_frozen() -> None:
    cfg = parse_config({"seed": 3})
    with pytest.raises(Exception):  # noqa: B017 - pydantic's frozen-instance error
        cfg.seed = 4  # type: ignore[misc]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services", *args], capture_output=True, text=True, timeout=120)


def test_cli_config_prints_effective_configuration(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text("seed = 42\n")
    r = _cli("config", "--config", str(f))
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["seed"] == 42


@pytest.mark.parametrize(
    "args",
    [
        ["config", "--config", "/nonexistent.toml"],
        ["simulate", "--days", "0"],
        ["simulate", "--policy", "nosuch"],
        ["simulate", "--case", "wind"],
        ["simulate", "--seed", "-3"],
        ["simulate", "--evs", "abc"],
        ["simulate", "--frobnicate"],
    ],
)
def test_cli_errors_exit_2_with_one_line(args: list[str]) -> None:
    r = _cli(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("evfleet: error:"), r.stderr
    assert "Traceback" not in r.stderr


def test_cli_bad_config_file_exits_2(tmp_path: Path) -> None:
    f = tmp_path / "c.json"
    f.write_text('{"fleet": {"battery_kwh": -1}}')
    r = _cli("simulate", "--config", str(f), "--out", str(tmp_path / "o"))
    assert r.returncode == 2
    assert r.stderr.strip() == f"evfleet: error: {f}: fleet.battery_kwh: Input should be greater than 0"
