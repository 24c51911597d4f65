"""`--sessions FILE` on the command line (docs/design.md §9.6): a generated file in both formats with malformed
rows, through `simulate` and `evaluate`; bad input as one line and exit 2."""

from __future__ import annotations

import csv
import json

import pytest

from services.cli import main
from tests.model.test_sessions import BAD_CSV
from tests.sessions_data import generate, write_csv, write_json


def _run(argv: list[str]) -> int:
    with pytest.raises(SystemExit) as info:
        main(argv)
    return int(info.value.code or 0)


@pytest.fixture
def files(tmp_path):
    sessions = generate(days=3, stations=5)
    return (write_csv(tmp_path / "s.csv.gz", sessions, BAD_CSV), write_json(tmp_path / "s.json", sessions),
            len(sessions))


def test_simulate_replays_both_formats_alike(tmp_path, files, capsys):
    csv_path, json_path, n = files
    summaries = []
    for path in (csv_path, json_path):
        out = tmp_path / path.name.replace(".", "_")
        assert _run(["simulate", "--sessions", str(path), "--case", "pv", "--out", str(out)]) == 0
        captured = capsys.readouterr()
        summary = json.loads((out / "summary.json").read_text())
        assert summary["days"] == 3 and summary["n_evs"] == 5  # the file's days and stations
        with (out / "sessions.csv").open() as f:
            rows = list(csv.DictReader(f))
        block = summary["sessions"]
        assert block["sessions"] == len(rows) <= n and block == json.loads((out / "sessions.json").read_text())
        assert sum(float(r["delivered_kwh"]) for r in rows) == pytest.approx(block["delivered_kwh"], rel=1e-5)
        assert block["delivered_kwh"] <= block["requested_kwh"] + 1e-9
        per_day = block["per_day"]
        assert [d["day"] for d in per_day] == [0, 1, 2]
        for key in ("sessions", "left_early", "overstays"):
            assert sum(d[key] for d in per_day) == block[key]
        assert [d["sessions"] for d in per_day] == [x["departures"] for x in summary["per_day"]]
        assert (out / "week.png").stat().st_size > 0
        assert "real drivers" in captured.out
        summaries.append(summary)
    a, b = summaries
    assert a["per_day"] == b["per_day"]
    assert {k: v for k, v in a["sessions"].items() if k != "file"} == {
        k: v for k, v in b["sessions"].items() if k != "file"}


def test_skipped_rows_are_reported(tmp_path, files, capsys):
    csv_path, _, _ = files
    assert _run(["simulate", "--sessions", str(csv_path), "--days", "1", "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert f"{len(BAD_CSV)} skipped" in err and "line " in err and "departure is not after arrival" in err


def test_bad_sessions_input_is_one_line(tmp_path, files, capsys):
    csv_path, _, _ = files
    empty = write_csv(tmp_path / "empty.csv", [], BAD_CSV[:1], gz=False)
    cases = [
        (["simulate", "--sessions", str(empty)], "no usable session"),
        (["simulate", "--sessions", str(tmp_path / "nope.csv")], "cannot read sessions file"),
        (["simulate", "--sessions", str(csv_path), "--evs", "4"], "--evs"),
        (["simulate", "--start", "2020-05-04"], "--start"),
        (["simulate", "--sessions", str(csv_path), "--start", "2021-01-01"], "no session"),
        (["simulate", "--sessions", str(csv_path), "--start", "May 4"], "--start"),
    ]
    for argv, match in cases:
        assert _run([*argv, "--out", str(tmp_path / "x")]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert match in err and len(err.splitlines()) == 1 and "Traceback" not in err, err


def test_evaluate_on_a_replay_reports_real_drivers(tmp_path, files, capsys):
    csv_path, _, _ = files
    out = tmp_path / "ev"
    assert _run(["evaluate", "--sessions", str(csv_path), "--case", "load", "--days", "2", "--no-on-off",
                 "--out", str(out)]) == 0
    data = json.loads((out / "results.json").read_text())
    drivers = data["drivers"]
    assert {"oracle", "greedy", "mpc", "uncontrolled"} <= set(drivers)
    # The oracle meets every stay that lasts to its declared departure (within reach), as every policy must, and
    # its objective bounds them all (a target for early leavers would make it no bound).
    assert drivers["oracle"]["controller_kwh"] == pytest.approx(0.0)
    rewards = {r["name"]: r["horizon_reward"] for r in data["policies"]}
    assert all(rewards["oracle"] >= v - 1e-6 for v in rewards.values())
    md = (out / "results.md").read_text()
    assert "oracle (real departures)" in md and "left early" in md
    assert (out / "sessions_week.png").stat().st_size > 0 and not data["bound_violations"]


def test_train_on_a_replay_and_evaluate_on_held_out_days(tmp_path, capsys):
    sessions = generate(days=5, stations=4, seed=3)
    path = write_json(tmp_path / "s.json", sessions)
    model = tmp_path / "train"
    assert _run(["train", "--sessions", str(path), "--case", "pv", "--start", "2020-05-04", "--days", "3",
                 "--trees", "3", "--iterations", "2", "--out", str(model)]) == 0
    log = (model / "training_log.csv").read_text().splitlines()
    assert len(log) == 1 + 3
    out = tmp_path / "ev"  # held out: the last two days of the file, after the warm-up day
    assert _run(["evaluate", "--sessions", str(path), "--case", "pv", "--start", "2020-05-07", "--days", "1",
                 "--model", str(model / "model.npz"), "--no-on-off", "--out", str(out)]) == 0
    drivers = json.loads((out / "results.json").read_text())["drivers"]
    assert {"fqi", "greedy", "mpc", "oracle"} <= set(drivers)
    assert drivers["fqi"]["sessions"] == drivers["greedy"]["sessions"] > 0


def test_config_file_source_and_commands_that_take_no_replay(tmp_path, files, capsys):
    csv_path, _, _ = files
    cfg = tmp_path / "site.toml"
    cfg.write_text(f'[fleet]\nsource = "sessions"\nsessions_file = "{csv_path}"\nsessions_start = "2020-05-05"\n')
    out = tmp_path / "sim"
    assert _run(["simulate", "--config", str(cfg), "--out", str(out)]) == 0  # the config file alone is enough
    summary = json.loads((out / "summary.json").read_text())
    assert summary["days"] == 2 and summary["config"]["time"]["epoch"].startswith("2020-05-05T00:00:00")
    capsys.readouterr()
    for argv in (["reproduce", "--quick"], ["calibrate", "--days", "2"]):
        assert _run([*argv, "--config", str(cfg), "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err.strip()
        assert "commute" in err and len(err.splitlines()) == 1


def test_train_and_evaluate_with_the_driver_model_by_default(tmp_path, capsys):
    """`train --sessions` fits the site's driver model and trains the learner with it beside one on declared
    departures; `evaluate --sessions` shows every policy with and without it, and its calibration (§9.7)."""
    from tests.drivers_data import habits

    path = write_csv(tmp_path / "h.csv.gz", habits(days=21))
    cfg = tmp_path / "small.toml"
    cfg.write_text("[drivers]\nmax_iter = 20\nfolds = 2\n")
    model = tmp_path / "train"
    assert _run(["train", "--sessions", str(path), "--case", "load", "--start", "2020-05-04", "--days", "10",
                 "--trees", "3", "--iterations", "2", "--config", str(cfg), "--out", str(model)]) == 0
    assert (model / "drivers.npz").is_file() and (model / "declared" / "model.npz").is_file()
    meta = json.loads(str(__import__("numpy").load(model / "model.npz")["meta"]))
    assert meta["learner"].get("driver_features") and "leaving_1h_kwh" in meta["features"]
    out = tmp_path / "ev"
    assert _run(["evaluate", "--sessions", str(path), "--case", "load", "--start", "2020-05-17", "--days", "5",
                 "--model", str(model / "model.npz"), "--no-on-off", "--config", str(cfg), "--out", str(out)]) == 0
    data = json.loads((out / "results.json").read_text())
    assert {"fqi", "fqi+drivers", "greedy", "greedy+drivers", "mpc", "mpc+drivers", "uncontrolled"} <= set(
        data["drivers"])
    cal = data["driver_model"]
    assert cal["stays"] > 0 and cal["stay_h"]["pinball"] < cal["stay_h"]["pinball_declared"]
    md = (out / "results.md").read_text()
    assert "gap closed" in md and "Driver model: fitted on" in md
    drivers = data["drivers"]
    assert drivers["greedy+drivers"]["left_early_kwh"] < drivers["greedy"]["left_early_kwh"]
    capsys.readouterr()
    # Without a driver model: only the declared rows; a model that reads one cannot run without it.
    out2 = tmp_path / "ev2"
    assert _run(["evaluate", "--sessions", str(path), "--case", "load", "--start", "2020-05-17", "--days", "2",
                 "--drivers", "none", "--no-on-off", "--config", str(cfg), "--out", str(out2)]) == 0
    assert "greedy+drivers" not in json.loads((out2 / "results.json").read_text())["drivers"]
    for argv, match in (
            (["evaluate", "--sessions", str(path), "--start", "2020-05-17", "--days", "2", "--model",
              str(model / "model.npz"), "--drivers", "none"], "reads a driver model"),
            (["evaluate", "--days", "1", "--drivers", "fit"], "only a sessions replay"),
            (["simulate", "--sessions", str(path), "--drivers", str(tmp_path / "nope.npz")], "does not exist")):
        assert _run([*argv, "--out", str(tmp_path / "x")]) == 2, argv
        err = capsys.readouterr().err.strip()
        errors = [line for line in err.splitlines() if "error" in line]  # after the file's one-line report
        assert len(errors) == 1 and match in errors[0] and "Traceback" not in err, err
