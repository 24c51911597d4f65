"""The day and real-driver tables fit an 80-column terminal: every figure whole, no cell cut short."""

from __future__ import annotations

import io

import pytest
from rich.console import Console

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.sim.simulator import simulate
from services.cli import helpers


@pytest.fixture
def narrow(monkeypatch) -> io.StringIO:
    text = io.StringIO()
    monkeypatch.setattr(helpers, "out", Console(file=text, width=80))
    return text


@pytest.mark.parametrize("case", [Case.load, Case.pv], ids=lambda c: c.value)
def test_the_day_table_shows_every_figure_whole_in_80_columns(case, narrow) -> None:
    result = simulate(Config(seed=1).with_fleet_size(2000), make_policy("uncontrolled"), 1, case)
    helpers.print_day_table(result)
    text = narrow.getvalue()
    assert "…" not in text and max(len(line) for line in text.splitlines()) <= 80
    d = result.days[0]
    assert f"{d.reward:,.1f}" in text and f"{d.energy_kwh:,.1f}" in text  # −7,992,883.2 fits: it was cut
    if case is Case.pv:
        assert f"{d.weather_class}/{d.forecast_class}" in text and "weather/I2: the day's weather class" in text


def test_the_drivers_table_shows_every_column_whole_in_80_columns(narrow) -> None:
    block = {"sessions": 1071, "assumed": 13, "requested_kwh": 11340.4, "delivered_kwh": 9550.2,
             "delivered_share": 0.842, "served": 950, "left_early": 180, "left_early_kwh": 1620.0,
             "controller": 0, "controller_kwh": 0.0, "unreachable": 3, "unreachable_kwh": 17.0, "overstays": 35}
    helpers.print_drivers_table({"uncontrolled": block, "greedy": block})
    text = narrow.getvalue()
    assert "…" not in text and max(len(line) for line in text.splitlines()) <= 80
    for cell in ("uncontrolled", "1071", "11,340", "9,550", "84%", "1,620", "(180)", "overst.", "35"):
        assert cell in text, cell
