"""`--out` that cannot be a directory is refused before any work, with one line and exit code 2 (issue 10, 3.1).

Every command that writes files is run with an `--out` that is a regular file, a path under a
regular file, or a directory it may not write to. The command's real work is replaced by a
tripwire: reaching it means the run would have started (and, before the fix, ended minutes later
in a traceback when the results had nowhere to go).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from services.cli.helpers import UserError, check_out_dir

TINY = ("--evs", "8")
# command → (its arguments before --out, the function doing its work: must not be reached)
COMMANDS: dict[str, tuple[tuple[str, ...], str]] = {
    "simulate": (("simulate", "--days", "1", *TINY), "common.sim.simulator.simulate"),
    "train": (("train", "--days", "1", "--trees", "2", "--iterations", "2", *TINY), "common.learn.training.train"),
    "calibrate": (("calibrate", "--days", "2"), "common.yardstick.calibration.calibrate"),
    "evaluate": (("evaluate", "--days", "1", *TINY), "common.yardstick.run.solve_oracle"),
    "reproduce": (("reproduce", "--quick", "--no-dqn"), "common.yardstick.reproduce.reproduce"),
    "schema": (("schema",), "common.wire.schema.write_schemas"),
    "up": (("up", "--policy", "greedy", "--days", "1", *TINY), "services.runner.run_services"),
    "aggregator": (("aggregator", "--policy", "greedy", "--connect", "tcp/127.0.0.1:9", *TINY),
                   "services.aggregator.service.run_aggregator"),
}


def _root_writes_anyway(path: Path) -> bool:
    """True when permission bits do not stop this process (root): then a chmod case proves nothing."""
    return os.access(path, os.W_OK)


def _bad_out(tmp_path: Path, variant: str) -> Path:
    if variant == "file":
        target = tmp_path / "results.txt"
        target.write_text("keep me\n")
        return target
    if variant == "under_file":
        (tmp_path / "plain").write_text("a file, not a folder\n")
        return tmp_path / "plain" / "out"
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    if _root_writes_anyway(locked):
        locked.chmod(0o700)
        pytest.skip("running as root, where chmod 0o500 does not stop writes; 'under_file' covers an "
                    "unwritable --out here")
    return locked if variant == "locked_dir" else locked / "out"


VARIANTS = ("file", "under_file", "locked_dir", "under_locked_dir")


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_a_bad_out_is_one_line_and_exit_2_before_any_work(command, variant, tmp_path, monkeypatch, cli) -> None:
    args, work = COMMANDS[command]
    module, _, name = work.rpartition(".")

    def tripwire(*_a, **_k):
        raise AssertionError(f"{command} started its work ({work}) before checking --out")

    monkeypatch.setattr(f"{module}.{name}", tripwire)
    out = _bad_out(tmp_path, variant)
    try:
        r = cli(*args, "--out", out)
    finally:
        for p in tmp_path.iterdir():
            if p.is_dir():
                p.chmod(0o700)  # let pytest clean up
    assert r.code == 2, r
    assert len(r.err_lines) == 1, r.err
    line = r.err_lines[0]
    assert line.startswith("evfleet: error: --out: ") and str(out) in line, line
    assert "Traceback" not in r.err + r.out
    if variant == "file":
        assert out.read_text() == "keep me\n"  # refused, not overwritten
    else:
        assert not out.exists()


def test_check_out_dir_creates_the_folder_and_says_why_it_refuses(tmp_path) -> None:
    made = check_out_dir(tmp_path / "a" / "b")
    assert made.is_dir() and not any(made.iterdir())  # the write probe leaves nothing behind
    (tmp_path / "f").write_text("x")
    with pytest.raises(UserError, match=r"^--store: .*/f is a file, not a directory$"):
        check_out_dir(tmp_path / "f", option="--store")
    with pytest.raises(UserError, match=r"^--out: cannot create .*/f/g: .*/f is not a directory$"):
        check_out_dir(tmp_path / "f" / "g")


def test_the_real_process_says_one_line_and_writes_nothing(tmp_path) -> None:
    """The console entry point end to end: `evaluate` with a file as --out fails at once, writes nothing."""
    target = tmp_path / "results"
    target.write_text("")
    r = subprocess.run([sys.executable, "-m", "services", "evaluate", "--days", "1", "--evs", "8", "--out",
                        str(target)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"evfleet: error: --out: {target} is a file, not a directory"]
    assert list(tmp_path.iterdir()) == [target] and target.read_text() == ""


def test_a_folder_without_write_permission_is_refused_even_when_tests_run_as_root(tmp_path, monkeypatch) -> None:
    """What the chmod cases above check as an ordinary user, with the permission answer faked (root
    writes anywhere): the bits say no, or the bits say yes and the probe write fails (a read-only mount)."""
    locked = tmp_path / "locked"
    locked.mkdir()
    real_access = os.access
    monkeypatch.setattr("services.cli.helpers.os.access",
                        lambda p, mode: False if Path(p) == locked else real_access(p, mode))
    with pytest.raises(UserError) as exc:
        check_out_dir(locked / "out")
    assert str(exc.value) == f"--out: cannot create {locked / 'out'}: no write permission in {locked}"
    with pytest.raises(UserError) as exc:
        check_out_dir(locked)
    assert str(exc.value) == f"--out: cannot write to {locked}"
    assert not (locked / "out").exists()

    def read_only(*_a, **_k):
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr("services.cli.helpers.os.access", real_access)
    monkeypatch.setattr("services.cli.helpers.tempfile.TemporaryFile", read_only)
    with pytest.raises(UserError) as exc:
        check_out_dir(tmp_path / "ro")
    assert str(exc.value) == f"--out: cannot write to {tmp_path / 'ro'}: Read-only file system"
