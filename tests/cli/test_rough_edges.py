"""What a new user hit (issue 10, part 3): model-file errors, the monitor's waits, -h / --version,
progress callbacks and plural wording. Every test here is fast; the live bus runs are in
`test_up_monitor.py`."""

from __future__ import annotations

import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import msgpack
import numpy as np
import pytest

from common.learn import dqn as dqn_mod
from common.learn.qmodel import ModelError, QModel
from common.model.config import Case, Config
from common.wire.bus import BusConfig, Keys, free_port, open_session
from common.wire.messages import Tick, encode
from common.yardstick.reproduce import PAPER_TABLE_II, PAPER_TABLE_III, ReproduceSettings
from common.yardstick.run import CaseEvaluation
from common.yardstick.tables import format_markdown, format_tables
from services.cli import app
from services.runner import TickWatch, UpOptions, local_endpoint, service_commands

# -- 2. a file that is not a model ------------------------------------------------------------------


def _not_models(tmp: Path) -> dict[str, Path]:
    """A directory, a text file, an empty file, a truncated .npz and one holding a pickled array."""
    (tmp / "folder").mkdir()
    (tmp / "notes.txt").write_text("this is not a model\n")
    (tmp / "empty.npz").write_bytes(b"")
    whole = tmp / "whole.npz"
    np.savez(whole, meta=np.array("{}"), feature=np.arange(1000), threshold=np.zeros(1000))
    (tmp / "truncated.npz").write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    pickled = tmp / "objects.npz"  # every array an evfleet model has, but `meta` is a Python object
    np.savez(pickled, meta=np.array([{"a": 1}], dtype=object), feature=np.zeros(1), threshold=np.zeros(1),
             left=np.zeros(1), right=np.zeros(1), value=np.zeros(1), roots=np.zeros(1))
    return {p.name: p for p in (tmp / "folder", tmp / "notes.txt", tmp / "empty.npz", tmp / "truncated.npz",
                                pickled)}


@pytest.mark.parametrize("name", ["folder", "notes.txt", "empty.npz", "truncated.npz", "objects.npz"])
def test_what_is_not_a_model_file_is_said_so_without_a_word_about_pickle(name, tmp_path) -> None:
    path = _not_models(tmp_path)[name]
    with pytest.raises(ModelError) as exc:
        QModel.load(path, Case.load)
    msg = str(exc.value)
    assert "pickle" not in msg.lower() and "\n" not in msg, msg
    assert msg.count(str(path)) == 1, msg
    expected = "not a readable evfleet model file" if name == "objects.npz" else "not an evfleet model file ("
    assert msg.startswith(f"{path}: {expected}"), msg


def _one_model_error(r, path: Path) -> str:
    assert r.code == 2, r
    assert len(r.err_lines) == 1, r.err
    line = r.err_lines[0]
    assert line.count(str(path)) == 1 and "pickle" not in line.lower() and "Traceback" not in r.err, line
    return line


def test_simulate_evaluate_and_up_name_a_text_model_once(tmp_path, monkeypatch, cli) -> None:
    text = tmp_path / "model.txt"
    text.write_text("hello\n")

    def tripwire(*_a, **_k):
        raise AssertionError("the run started")

    monkeypatch.setattr("services.runner.run_services", tripwire)
    out = tmp_path / "out"
    for args in (("simulate", "--days", "1", "--evs", "8"), ("evaluate", "--days", "1", "--evs", "8"),
                 ("up", "--days", "1", "--evs", "8")):
        line = _one_model_error(cli(*args, "--model", text, "--out", out), text)
        assert f"{text}: not an evfleet model file (" in line, line
    line = _one_model_error(cli("up", "--model", tmp_path, "--out", out), tmp_path)  # a directory
    assert line == f"evfleet: error: --model: {tmp_path}: not an evfleet model file (a directory; give the " \
                   "model.npz that `evfleet train` wrote)"


def test_the_aggregator_falls_back_to_greedy_naming_a_text_model_once(tmp_path, monkeypatch, cli) -> None:
    text = tmp_path / "model.txt"
    text.write_text("hello\n")
    seen: dict = {}

    def fake_run(cfg, bus, case, pol, opts, core_hook=None, on_tick=None):
        seen.update(policy=pol.name, flags=dict(opts.flags))
        raise KeyboardInterrupt  # stop here: the service would now join the bus

    monkeypatch.setattr("services.aggregator.service.run_aggregator", fake_run)
    r = cli("aggregator", "--model", text, "--evs", "8", "--connect", "tcp/127.0.0.1:9")
    assert r.code == 130
    assert len(r.err_lines) == 1 and r.err_lines[0].count(str(text)) == 1, r.err
    assert "not an evfleet model file" in r.err and "greedy fallback" in r.err and "pickle" not in r.err
    assert seen["policy"] == "greedy" and seen["flags"]["policy"].count(str(text)) == 1


@pytest.mark.skipif(not dqn_mod.available(), reason="the DQN baseline needs the drl extra")
def test_evaluate_dqn_with_a_text_file_says_it_is_not_a_dqn_model(tmp_path, cli) -> None:
    text = tmp_path / "dqn.zip"
    text.write_text("hello\n")
    (tmp_path / "dqn.json").write_text("{}")
    for given in (text, tmp_path):  # the file, or its directory
        line = _one_model_error(cli("evaluate", "--days", "1", "--evs", "8", "--dqn", given, "--out",
                                    tmp_path / "out"), text)
        assert f"{text}: not an evfleet DQN model file (not a zip archive" in line, line


# -- 3. `up` says how to watch it; `monitor` says what it waits for and bounds the wait ------------------


def test_up_prints_the_monitor_line_of_its_own_router_and_site(tmp_path, monkeypatch, cli) -> None:
    used: list[UpOptions] = []

    def fake_run(opts, on_poll=None):
        used.append(opts)
        on_poll()  # the run is going past WATCH_AFTER_S (0 here)
        on_poll()
        raise KeyboardInterrupt

    monkeypatch.setattr("services.runner.run_services", fake_run)
    monkeypatch.setattr("services.runner.WATCH_AFTER_S", 0.0)
    r = cli("up", "--case", "load", "--policy", "greedy", "--days", "1", "--evs", "8", "--out", tmp_path)
    assert r.code == 130
    opts = used[0]
    assert opts.port  # chosen before the run, so that it can be printed
    line, web = r.err_lines[:2]  # once, however often polled
    assert line == f"watch it live: evfleet monitor --connect {local_endpoint(opts.port)} --site {opts.site}"
    assert web == (f"  or in a browser: evfleet monitor --web --connect {local_endpoint(opts.port)} --site "
                   f"{opts.site} (it prints the page's URL)")
    assert sum("watch it live" in e for e in r.err_lines) == 1
    agg = service_commands(opts, opts.port)["aggregator"]  # what the telemetry's publisher is told
    shown = line.split()
    assert shown[shown.index("--connect") + 1] == agg[agg.index("--connect") + 1]
    assert shown[shown.index("--site") + 1] == agg[agg.index("--site") + 1]


def test_up_says_nothing_of_watching_a_run_over_before_it_is_worth_it(tmp_path, monkeypatch, cli) -> None:
    def fake_run(opts, on_poll=None):
        on_poll()  # at once: far within WATCH_AFTER_S
        raise KeyboardInterrupt

    monkeypatch.setattr("services.runner.run_services", fake_run)
    r = cli("up", "--case", "load", "--policy", "greedy", "--days", "1", "--evs", "8", "--out", tmp_path)
    assert r.code == 130 and "watch it live" not in r.err and "monitor --" not in r.err, r.err


def test_monitor_without_a_router_gives_up_after_its_timeout_with_one_line() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "services", "monitor", "--connect", endpoint, "--timeout", "1"],
                       capture_output=True, text=True, timeout=60)
    took = time.monotonic() - t0
    assert r.returncode == 1, r.stderr
    assert r.stderr.strip().splitlines() == [f"evfleet: error: monitor: no router answered at {endpoint} within 1 s"]
    assert took < 20, took  # the import, then one second


def test_monitor_says_what_it_waits_for(tmp_path, cli) -> None:
    port = free_port()
    router = BusConfig(mode="router", connect=(), listen=(f"tcp/127.0.0.1:{port}",))
    with open_session(router):
        r = cli("monitor", "--connect", f"tcp/127.0.0.1:{port}", "--site", "s1", "--timeout", "0.2")
    assert r.code == 0, r
    assert r.err_lines == [f"monitor: waiting for telemetry on {Keys('s1').telemetry} via tcp/127.0.0.1:{port}",
                           "monitor: 0 telemetry messages"]


@pytest.mark.parametrize("args", [("--timeout", "0"), ("--timeout", "-1"), ("--timeout", "nan"), ("--count", "0"),
                                  ("--count", "-3")])
def test_monitor_refuses_a_timeout_or_count_that_cannot_be(args, monkeypatch, cli) -> None:
    def tripwire(*_a, **_k):
        raise AssertionError("the monitor started")

    monkeypatch.setattr("services.monitor.run_monitor", tripwire)
    r = cli("monitor", "--connect", "tcp/127.0.0.1:9", *args)
    assert r.code == 2, r
    assert len(r.err_lines) == 1 and args[0] in r.err_lines[0] and "Traceback" not in r.err, r.err


# -- 6. -h and --version ------------------------------------------------------------------------------


def test_version(cli) -> None:
    r = cli("--version")
    assert r.code == 0 and r.out == f"evfleet {metadata.version('evfleet')}\n" and r.err == ""


def test_h_is_help_everywhere(cli) -> None:
    import typer

    r = cli("-h")
    assert r.code == 0 and "Usage: evfleet" in r.out and "--version" in r.out
    names = sorted(typer.main.get_command(app).commands)  # type: ignore[attr-defined]
    assert {"simulate", "up", "monitor", "evaluate", "secure-profile"} <= set(names)
    for name in names:
        r = cli(name, "-h")
        assert r.code == 0 and f"Usage: evfleet {name}" in r.out, (name, r)
    from common.control.registry import policy_names

    for name in ("evaluate", "up", "simulate"):  # every policy a command can run is named in its help
        text = " ".join(cli(name, "-h").out.replace("│", " ").split())
        assert all(p in text for p in policy_names()), (name, [p for p in policy_names() if p not in text])


# -- 8. progress: the callbacks behind the bars ----------------------------------------------------------


def test_evaluate_policies_reports_each_solve_and_run() -> None:
    from common.yardstick.run import evaluate_policies

    calls: list[tuple[str, int, int]] = []
    cfg = Config(seed=21).with_fleet_size(8)
    evaluate_policies(cfg, Case.load, 1, {}, baselines=("greedy", "latest"), record_soc=False,
                      on_progress=lambda *a: calls.append(a))
    assert calls == [("continuous oracle", 0, 4), ("on/off oracle", 1, 4), ("greedy", 2, 4), ("latest", 3, 4),
                     ("done", 4, 4)]


def test_calibrate_reports_each_day() -> None:
    from common.yardstick.calibration import calibrate

    days: list[int] = []
    calibrate(Config().with_fleet_size(8), days=3, on_day=days.append)
    assert days == [1, 2, 3]


class _Bar:
    """A stand-in for rich's Progress: records the totals and completions a command gives it."""

    disable = False

    def __init__(self) -> None:
        self.tasks: dict[int, dict] = {}

    def __enter__(self) -> _Bar:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def add_task(self, description: str, total: float | None = None, **_k: object) -> int:
        self.tasks[len(self.tasks)] = {"total": total, "completed": [0]}
        return len(self.tasks) - 1

    def update(self, task: int, completed: float | None = None, total: float | None = None,
               advance: float | None = None, **_k: object) -> None:
        t = self.tasks[task]
        if total is not None:
            t["total"] = total
        if advance is not None:
            completed = t["completed"][-1] + advance
        if completed is not None:
            t["completed"].append(completed)

    def advance(self, task: int, n: float = 1) -> None:
        self.update(task, advance=n)


def test_the_evaluate_and_calibrate_bars_count_real_work(tmp_path, monkeypatch, cli) -> None:
    bars: list[_Bar] = []

    def make() -> _Bar:
        bars.append(_Bar())
        return bars[-1]

    monkeypatch.setattr("services.cli.evaluate.progress", make)
    monkeypatch.setattr("services.cli.offline.progress", make)
    r = cli("evaluate", "--days", "1", "--evs", "8", "--no-on-off", "--out", tmp_path / "ev")
    assert r.code == 0, r.err
    task = bars[-1].tasks[0]
    assert task["total"] == 6 and task["completed"] == [0, 0, 1, 2, 3, 4, 5, 6]  # oracle + 5 baselines
    config = tmp_path / "small.toml"
    config.write_text("[fleet]\nn_evs = 8\n")
    r = cli("calibrate", "--days", "2", "--config", config, "--out", tmp_path / "cal")
    assert r.code == 0, r.err
    task = bars[-1].tasks[0]
    assert task["total"] == 2 and task["completed"] == [0, 1, 2]


def test_tick_watch_follows_the_simulator_clock_and_ignores_garbage() -> None:
    port = free_port()
    router = BusConfig(mode="router", connect=(), listen=(f"tcp/127.0.0.1:{port}",))
    client = BusConfig(site="w", connect=(f"tcp/127.0.0.1:{port}",))
    with open_session(router), open_session(client) as pub:
        watch = TickWatch("w", port).start()
        try:
            assert watch.connected.wait(20)
            deadline = time.monotonic() + 20
            step = 0
            while watch.steps == 0 and time.monotonic() < deadline:  # until its subscription is known
                step += 1
                pub.put(Keys("w").clock, encode(Tick(seq=step, time=0.0, step=step)))
                time.sleep(0.01)
            assert watch.steps > 0
            pub.put(Keys("w").clock, b"\xc1")
            pub.put(Keys("w").clock, msgpack.packb({"v": 1, "step": "many"}))
            pub.put(Keys("w").ack, encode(Tick(seq=1, time=0.0, step=10**6)))
            pub.put(Keys("w").clock, encode(Tick(seq=step + 1, time=0.0, step=step + 100, end=True)))
            while watch.steps != step + 100 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert watch.steps == step + 100  # the ack key and the garbage were not counted
        finally:
            watch.stop()
        assert not watch._thread.is_alive()


def test_tick_watch_without_a_router_never_fails_and_stops_promptly() -> None:
    watch = TickWatch("w", free_port(), attempt_ms=200).start()
    time.sleep(0.5)
    t0 = time.monotonic()
    watch.stop()
    assert time.monotonic() - t0 < 5 and not watch._thread.is_alive() and watch.steps == 0


# -- 9. one day, two days -----------------------------------------------------------------------------


@pytest.mark.parametrize("days", [1, 2])
def test_evaluation_text_counts_days_in_good_english(days) -> None:
    ev = CaseEvaluation(Case.load, days, 0, 8, "digest", runs={}, rows=[])
    text = format_markdown(ev)
    expected = "1 held-out day (after 1 warm-up day)" if days == 1 else "2 held-out days (after 1 warm-up day)"
    assert expected in text, text
    assert "1 held-out days" not in text and "1 warm-up days" not in text


def _tables_data(n: int) -> dict:
    """Tables II and III for a reproduction of `n` training days, `n` seeds, `n` held-out days, snapshot `n`."""
    s = ReproduceSettings(train_days=(("load", n), ("ramp", n), ("pv", n)), seeds=tuple(range(n)), eval_days=n,
                          snapshot_days=(0, n))
    names = ("oracle", "greedy", "fqi", "fqi_paper", "fqi_paper_day0", f"fqi_paper_day{n}", "dqn", "dqn_day0",
             f"dqn_day{n}")
    fields = ("measure", "on_off_multiple", "share_of_oracle", "vs_greedy", "forced_per_day", "misses")
    case = {"train_days": n, "seeds": list(range(n)), "rows": {k: {f: [1.0] * n for f in fields} for k in names}}
    data = {"settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in s.__dict__.items()},
            "eval_seed_rule": "evaluation seed = training seed + 1000", "dqn_included": True,
            "cases": {"load": case, "ramp": case, "pv": case}, "paper_table_ii": PAPER_TABLE_II,
            "paper_table_iii": PAPER_TABLE_III, "timings_s": {"total": 1.0}}
    data["settings"]["train_days"] = dict(s.train_days)
    return data


def test_reproduction_tables_count_days_and_seeds_in_good_english() -> None:
    one, two = format_tables(_tables_data(1)), format_tables(_tables_data(2))
    for wrong in ("1 held-out days", "After 1 days", "1 seeds"):
        assert wrong not in one, wrong
    assert "1 held-out day (" in one and "After 1 day (Q after day 1)" in one and "| After 1 day |" in one
    assert "1 seed (0)" in one
    assert "2 held-out days (" in two and "After 2 days (Q after day 2)" in two and "| After 2 days |" in two
    assert "2 seeds (0, 1)" in two



def test_reproduction_tables_give_one_seed_no_spread() -> None:
    one, two = format_tables(_tables_data(1)), format_tables(_tables_data(2))
    assert "1 (1 seed)" in one and "100.0% (1 seed)" in one and "± 0" not in one
    assert "1 ± 0" in two and "(1 seed)" not in two


def test_reproduce_without_the_drl_extra_says_so_with_the_install_line_intact(tmp_path, monkeypatch, cli) -> None:
    def stop(*_a, **_k):
        raise KeyboardInterrupt  # the note is out: no need to run it

    monkeypatch.setattr("common.learn.dqn.available", lambda: False)
    monkeypatch.setattr("common.yardstick.reproduce.reproduce", stop)
    r = cli("reproduce", "--quick", "--out", tmp_path / "rep")
    notes = [line for line in r.err_lines if "DQN left out" in line]
    assert len(notes) == 1 and "pip install -e '.[drl]'" in notes[0], r.err  # markup ate `[drl]`
