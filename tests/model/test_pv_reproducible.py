"""The PV curve, and a learner trained on it, are the same on every CPU (common/model/pv.py, "Reproducible").

numpy computes exp, log, arccos, … with AVX-512 kernels on one machine and the C library's on another; the
results differ in their last bits, and a learner trained on PV differed from day 3 on (issue 24). Here the
inputs of the curve are nudged by a few ulps, and numpy's runtime dispatch is switched off in a subprocess
(`NPY_DISABLE_CPU_FEATURES`, what another CPU would run): the curve and a short training log must not move.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pvlib
import pytest

from common.model import pv as pv_mod
from common.model.config import Config, parse_config

pytestmark = pytest.mark.filterwarnings("ignore:.*dayofyear is deprecated")
ROOT = Path(__file__).resolve().parents[2]


def _config(source: str) -> Config:
    data = Config().model_dump(mode="json")
    data["pv"]["source"] = source
    return parse_config(data)


def _curves(config: Config, days: range) -> tuple[np.ndarray, list[int], np.ndarray, float]:
    pv_mod._geometry.cache_clear()
    pv_mod._tmy_block.cache_clear()
    src = pv_mod.make_pv_source(config)
    out = [src.day(d) for d in days]
    clear = np.array([pv_mod.clear_sky_kw(config, d) for d in days])
    yield_ = pv_mod.expected_daily_kwh_per_kwp(config, range(10))
    return np.array([o.kw for o in out]), [o.weather_class for o in out], clear, yield_


@pytest.mark.parametrize("source", ["model", "tmy"])
def test_a_few_ulps_in_the_irradiance_do_not_move_the_curve(source: str, monkeypatch: pytest.MonkeyPatch) -> None:
    config = _config(source)
    days = range(0, 40, 3)
    before = _curves(config, days)
    real_total, real_position = pvlib.irradiance.get_total_irradiance, pvlib.location.Location.get_solarposition

    def nudged_total(*args: object, **kwargs: object) -> object:  # what another machine's arccos, exp, … give
        out = real_total(*args, **kwargs)
        return {k: v * (1.0 + 3 * np.finfo(float).eps) for k, v in out.items()}

    def nudged_position(self: object, *args: object, **kwargs: object) -> object:
        sp = real_position(self, *args, **kwargs)
        return sp.assign(apparent_zenith=sp["apparent_zenith"] * (1.0 - 2 * np.finfo(float).eps))

    monkeypatch.setattr(pvlib.irradiance, "get_total_irradiance", nudged_total)
    monkeypatch.setattr(pvlib.location.Location, "get_solarposition", nudged_position)
    try:
        after = _curves(config, days)
    finally:
        monkeypatch.undo()
        pv_mod._geometry.cache_clear()
        pv_mod._tmy_block.cache_clear()
    assert np.array_equal(before[0], after[0])  # bit for bit
    assert before[1] == after[1]
    assert np.array_equal(before[2], after[2])
    assert before[3] == after[3]
    assert before[0].max() > 10  # a real curve, not an empty one


_PROBE = """
import hashlib, json, sys
from common.model.config import Case, Config
from common.learn.fqi import FittedQIteration
from common.learn.training import train
from common.model.pv import make_pv_source
cfg = Config().with_fleet_size(40)
src = make_pv_source(cfg)
curve = hashlib.sha256(b"".join(src.day(d).kw.tobytes() for d in range(30))).hexdigest()
res = train(cfg, Case.pv, 3, FittedQIteration(n_estimators=20, n_iterations=8, random_state=0))
log = [[e.reward, e.pv_utilisation, e.forced, e.convergence] for e in res.log]
print(json.dumps({"curve": curve, "log": log, "q": hashlib.sha256(res.model.forest.value.tobytes()).hexdigest()}))
"""


def _dispatched() -> list[str]:
    """The CPU features numpy dispatches to on this machine beyond its baseline (what an older CPU lacks)."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]


def _probe(disable: list[str]) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "NPY_DISABLE_CPU_FEATURES"}
    if disable:
        env["NPY_DISABLE_CPU_FEATURES"] = " ".join(disable)
    out = subprocess.run([sys.executable, "-c", _PROBE], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_another_cpus_numpy_gives_the_same_curve_and_training() -> None:
    features = _dispatched()
    if not features:
        pytest.skip("numpy dispatches to nothing beyond its baseline on this CPU: no other code path to compare")
    here, there = _probe([]), _probe(features)
    assert here["curve"] == there["curve"]
    assert here["log"] == there["log"]
    assert here["q"] == there["q"]
    assert len(here["log"]) == 3
