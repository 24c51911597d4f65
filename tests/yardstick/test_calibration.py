"""The calibration report measures the fleet model as built, and reads the Caltech sessions right."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.control.registry import make_policy
from common.model.config import Config
from common.sim.simulator import simulate
from common.yardstick.calibration import calibrate, caltech_sessions, format_calibration, plot_calibration

DAYS = 6


@pytest.fixture(scope="module")
def report() -> dict:
    return calibrate(Config(), days=DAYS)


def test_deterministic_and_json_ready(report: dict) -> None:
    again = calibrate(Config(), days=DAYS)
    assert again == report
    assert json.loads(json.dumps(report)) == report


def test_recording_does_not_change_the_simulation(report: dict) -> None:
    sim = simulate(Config(), make_policy("uncontrolled"), DAYS)
    energy = np.array([d.energy_kwh for d in sim.days[1:]])
    assert report["energy"]["charged_kwh_per_day"]["mean"] == pytest.approx(energy.mean(), abs=1e-3)
    assert report["energy"]["expected_daily_kwh"] == pytest.approx(sim.expected_daily_kwh, abs=1e-3)


def test_uncontrolled_charges_what_is_driven(report: dict) -> None:
    e = report["energy"]
    assert e["charged_kwh_per_day"]["mean"] == pytest.approx(e["expected_daily_kwh"], rel=0.05)
    assert e["charged_kwh_per_day"]["mean"] == pytest.approx(e["driven_kwh_per_day"]["mean"], rel=0.02)
    assert e["deadline_misses"] == 0


def test_plug_shares(report: dict) -> None:
    share = report["plugged_share_by_hour"]
    for key in ("all", "home", "work"):
        assert len(share[key]) == 24
        assert all(0.0 <= x <= 1.0 for x in share[key])
    assert np.allclose(np.add(share["home"], share["work"]), share["all"], atol=1e-3)
    assert share["all"][3] >= 0.95 and share["home"][3] >= 0.95
    assert share["work"][12] >= 0.9
    assert min(share["all"]) < 0.9  # someone is on the road at rush hour


def test_soc_drop_in_design_band(report: dict) -> None:
    s = report["soc_drop_per_day"]
    assert 0.18 <= s["p50"] <= 0.54
    assert s["p10"] <= s["p50"] <= s["p90"]
    assert s["p10"] >= 0.15 and s["p90"] <= 0.60


def test_work_hours_and_pv(report: dict) -> None:
    m = report["work"]["model"]
    assert 7.0 <= m["arrival_h"]["mean"] <= 9.5
    assert 16.0 <= m["departure_h"]["mean"] <= 18.0
    assert sum(m["arrival_hist"]) == pytest.approx(1.0, abs=1e-3)
    diff = report["work"]["model_minus_caltech"]["arrival_h"]["mean"]
    assert diff == pytest.approx(m["arrival_h"]["mean"] - report["work"]["caltech"]["arrival_h"]["mean"],
                                 abs=1e-3)
    pv = report["pv"]
    assert pv["clear_day_kwh"] > 0 and 0 < pv["mean_day_kwh"] <= pv["clear_day_kwh"] * 1.1
    room = pv["absorbable_at_work_kwh_per_day"]["mean"]
    # EVs leave home full, so the room at work is about the morning trips: half the daily energy.
    assert room == pytest.approx(report["energy"]["expected_daily_kwh"] / 2, rel=0.1)
    assert pv["clear_day_over_absorbable_at_work"] == pytest.approx(pv["clear_day_kwh"] / room, rel=1e-3)


def test_needs_a_measured_day() -> None:
    with pytest.raises(ValueError):
        calibrate(Config(), days=1)


def test_caltech_sessions() -> None:
    df = caltech_sessions()
    assert len(df) == 1269
    for col in ("arrival_h", "departure_h"):
        assert ((df[col] >= 0) & (df[col] < 24)).all()
    # A session without a user input (claimed false) declared nothing: the file's estimate is the truth filled in.
    est = df.loc[df["claimed"], "estimated_departure_h"]
    assert ((est >= 0) & (est < 24)).all() and df.loc[~df["claimed"], "estimated_departure_h"].isna().all()
    assert 0 < (~df["claimed"]).sum() < len(df)
    assert (df["duration_h"] > 0).all()
    wk = df[df["weekday"]]
    assert 0 < len(wk) < len(df)
    assert (wk["arrival"].dt.day_of_week < 5).all()
    assert (df.loc[~df["weekday"], "arrival"].dt.day_of_week >= 5).all()
    assert 6.0 <= wk["arrival_h"].mean() <= 12.0
    # First row of the file: 2020-02-01 09:25:26-08:00 is 09:25:26 local.
    assert df["arrival_h"].iloc[0] == pytest.approx(9 + 25 / 60 + 26 / 3600)


def test_caltech_offsets_become_local_hours(tmp_path: Path) -> None:
    csv = tmp_path / "s.csv"
    csv.write_text(
        "arrival,departure,requested_energy (kWh),delivered_energy (kWh),station_id,session_id,"
        "estimated_departure,claimed\n"
        # 16:00 UTC in April is 09:00 PDT; the departure is written in PDT, the estimate in UTC.
        "2020-04-01 16:00:00+00:00,2020-04-01 17:30:00-07:00,10,5,CA-1,a,2020-04-02 00:00:00+00:00,True\n"
        # 17:00 UTC in February is 09:00 PST.
        "2020-02-01 17:00:00+00:00,2020-02-01 12:00:00-08:00,10,5,CA-1,b,2020-02-01 12:00:00-08:00,False\n"
    )
    df = caltech_sessions(csv)  # in order of arrival; b declared nothing (claimed false)
    assert df["session_id"].tolist() == ["b", "a"]
    assert df["arrival_h"].tolist() == pytest.approx([9.0, 9.0])
    assert df["departure_h"].tolist() == pytest.approx([12.0, 17.5])
    assert np.isnan(df["gap_h"].iloc[0]) and df["gap_h"].iloc[1] == pytest.approx(0.5)
    assert df["weekday"].tolist() == [False, True]  # a Saturday and a Wednesday


def test_plot_and_format(report: dict, tmp_path: Path) -> None:
    path = tmp_path / "calibration.png"
    plot_calibration(report, path)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    text = format_calibration(report)
    assert text.count("| --- |") >= 1 and "Caltech" in text and "expected daily energy" in text
