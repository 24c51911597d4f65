"""The driver model's calibration as evaluate prints it: a model worse than the declarations is said to be worse."""

from __future__ import annotations

from common.yardstick.sessions import calibration_markdown


def _target(pinball: float, declared: float) -> dict:
    per = [{"level": 0.5, "pinball": pinball, "pinball_declared": declared, "coverage": 0.5}]
    return {"per_level": per, "pinball": pinball, "pinball_declared": declared, "skill": 1.0 - pinball / declared,
            "coverage_error": 0.0}


def test_the_summary_says_better_or_worse_than_the_declarations():
    c = {"stays": 2, "fitted_on": 100, "levels": [0.5], "stay_h": _target(1.687, 1.542),
         "energy_kwh": _target(4.075, 10.778)}
    text = calibration_markdown(c)
    assert "mean pinball 1.687 against 1.542 declared (9% worse)" in text
    assert "mean pinball 4.075 against 10.778 declared (62% better)" in text
    assert "-" + "9%" not in text
