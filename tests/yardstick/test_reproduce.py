"""`evfleet reproduce --quick`: end to end, with the tables' rows and columns (and the DQN when installed)."""

from __future__ import annotations

import json

import pytest

from common.learn import dqn
from common.yardstick.reproduce import PAPER_TABLE_II
from common.yardstick.tables import TABLE_ROWS, format_tables, table_controllers, table_ii, table_iii, table_paired
from services.cli import main

CONTROLLERS = ("oracle", "oracle_on_off", "oracle_on_off_schedule", "mpc", "greedy", "fqi", "fqi_paper",
               "fqi_paper_day0", "fqi_paper_day1", "uncontrolled", "latest", "random")


@pytest.mark.slow
def test_reproduce_quick_end_to_end(tmp_path, capsys) -> None:
    out = tmp_path / "rep"
    with pytest.raises(SystemExit) as exc:
        # the paper's algorithm on seeds 0 and 1 only: its rows are empty on seed 2
        main(["reproduce", "--quick", "--out", str(out), "--paper-seeds", "1", "--paper-seeds", "0"])
    assert exc.value.code == 0
    data = json.loads((out / "tables.json").read_text())
    assert data["settings"]["quick"] is True and data["settings"]["seeds"] == [0, 1, 2]
    assert data["settings"]["paper_seeds"] == [0, 1]
    assert set(data["cases"]) == {"load", "ramp", "pv"}
    for case, c in data["cases"].items():
        rows = c["rows"]
        assert set(CONTROLLERS) <= set(rows), case
        oracle = rows["oracle"]["measure"]
        for name, row in rows.items():
            assert all(len(v) == 3 for v in row.values()), (case, name)
            # nothing beats the bound (a policy could only on the reported days by spending on the warm-up)
            if name != "oracle" and case != "pv":
                assert all(v is None or v <= o + 1e-6 * max(1.0, abs(o))
                           for v, o in zip(row["measure"], oracle, strict=True))
        for name in ("fqi_paper", "fqi_paper_day0", "fqi_paper_day1"):
            paper = rows[name]["measure"]
            assert paper[0] is not None and paper[1] is not None and paper[2] is None, (case, name)
        assert rows["greedy"]["vs_greedy"] == [0.0, 0.0, 0.0]
        # The learned controllers act on their own Q (load: fqi +58, +47, −353 a day against greedy on the three
        # seeds; the paper's −10,184, −4,180): a run that acted like greedy would show 0 everywhere.
        # On PV at this size (12 EVs, 3 training days) evfleet's learner may end exactly at greedy's n_max on
        # every seed (it does since the PV curve is quantised: 0.625, 0.889, 0.667 PV used, greedy's own), so
        # there only the paper's is held to acting: its Q from scratch each day is far from greedy (−0.17, −0.49).
        for name in ("fqi", "fqi_paper") if case != "pv" else ("fqi_paper",):
            assert any(v not in (0.0, None) for v in rows[name]["vs_greedy"]), (case, name)
        if case != "pv":  # ... and not at random: under a third of its error (load −545 against −7,150 on seed 0)
            assert all(f > 0.3 * r for f, r in zip(rows["fqi"]["measure"], rows["random"]["measure"], strict=True))
        if case != "pv":
            assert rows["oracle_on_off"]["on_off_multiple"] == pytest.approx([1.0, 1.0, 1.0])
        assert len(table_paired(data, case)) == 3
        labels = [r[0] for r in table_controllers(data, case)]
        assert labels[:5] == ["continuous oracle (bound)", "on/off oracle (bound of an on/off fleet)",
                              "on/off oracle's schedule, replayed", "MPC (plugged EVs, reference / PV forecast ahead)",
                              "myopic greedy"]
        assert [b["mip_gap"] for b in c["on_off_bound"]] == [0.0, 0.0, 0.0]
    assert all(0.0 <= v <= 1.0 + 1e-9 for v in data["cases"]["pv"]["rows"]["fqi"]["measure"])

    rows = table_ii(data)
    assert len(rows) == len(TABLE_ROWS) == 6
    assert all(len(r) == 7 for r in rows)
    assert rows[0][2] == "-105" and rows[3][4] == "-136" and rows[3][6] == "90.1%"
    assert [r[2] for r in rows[:4]] == [f"{PAPER_TABLE_II['load'][k]:,.0f}" for k in ("oracle", "initial", "day36",
                                                                                       "final")]
    md = (out / "tables.md").read_text()
    assert md == format_tables(data)
    assert "Table A" in md and "Table II" in md and "Table III" in md and "Quick run" in md
    assert "trained on 2 seeds (0, 1) only" in md
    for case in ("load", "ramp", "pv"):
        assert (out / case / "results.md").exists() and (out / case / "power_day.png").exists()
    assert (out / "training_curves.png").exists()
    assert (out / "models" / "load" / "fqi_seed0.npz").exists() and (out / "models" / "load" /
                                                                     "fqi_paper_seed0.npz").exists()

    t3 = table_iii(data)
    if dqn.available():
        assert data["dqn_included"] is True
        assert t3 is not None and len(t3) == 4 and all(len(r) == 5 for r in t3)
        assert [r[4] for r in t3] == ["-105", "-6,568", "-6,243", "-5,732"]
        assert len(data["cases"]["load"]["rows"]["dqn"]["measure"]) == 3
        assert (out / "models" / "load" / "dqn_seed0" / "dqn.json").exists()
        ev = json.loads((out / "load" / "results.json").read_text())
        assert {"dqn", "dqn_day0", "fqi", "fqi_paper", "fqi_paper_day0", "mpc", "greedy"} <= {
            p["name"] for p in ev["policies"]}
    else:
        assert t3 is None and "DQN not run" in md


def test_reproduce_paper_seeds_must_be_among_the_seeds(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--quick", "--out", str(tmp_path / "rep"), "--paper-seeds", "7"])
    assert exc.value.code == 2
    assert "7 not among the run's seeds" in capsys.readouterr().err
    assert not (tmp_path / "rep").exists()
