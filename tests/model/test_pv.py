"""PV generation (common/model/pv.py): plant geometry, the weather-class model, the TMY replay, errors."""

from __future__ import annotations

import time
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
import pandas as pd
import pvlib
import pytest

from common.model.config import Config, parse_config
from common.model.pv import (
    IRRADIANCE_QUANTUM_W_M2,
    PVDataError,
    PVDay,
    PVSource,
    clear_sky_kw,
    make_pv_source,
    tmy_path,
)

STEP_H = 10 / 60  # default δs in hours
LA = "America/Los_Angeles"

# pvlib 0.16 calls DatetimeIndex.dayofyear, deprecated in pandas 3 (direct pvlib calls below)
pytestmark = pytest.mark.filterwarnings("ignore:.*dayofyear is deprecated")


def make_config(seed: int = 0, epoch: str | None = None, n_evs: int | None = None, **pv: object) -> Config:
    data = Config().model_dump(mode="json")
    data["seed"] = seed
    data["pv"].update(pv)
    if epoch is not None:
        data["time"]["epoch"] = epoch
    if n_evs is not None:
        data["fleet"]["n_evs"] = n_evs
    return parse_config(data)


def kwh(kw: np.ndarray) -> float:
    return float(kw.sum() * STEP_H)


def step_midpoints(config: Config, d: int) -> pd.DatetimeIndex:
    start = pd.Timestamp(config.time.local_epoch() + timedelta(days=d)).tz_convert("UTC")
    n = config.time.steps_per_day
    return start + pd.to_timedelta((np.arange(n) + 0.5) * config.time.sim_step_min, unit="min")


def solar_noon_local(config: Config, d: int) -> pd.Timestamp:
    day = pd.DatetimeIndex([pd.Timestamp(config.time.local_epoch() + timedelta(days=d))])
    pv = config.pv
    transit = pvlib.solarposition.sun_rise_set_transit_spa(day, pv.latitude, pv.longitude)["transit"].iloc[0]
    return pd.Timestamp(transit).tz_convert(LA)


@pytest.fixture(scope="module")
def base() -> Config:
    return make_config()


@pytest.fixture(scope="module")
def tmy_cfg() -> Config:
    return make_config(source="tmy")


@pytest.fixture(scope="module")
def epw() -> pd.DataFrame:
    data, _ = pvlib.iotools.read_epw(tmy_path(Config()))
    return data


# ---------------------------------------------------------------------------------------------
# Plant geometry and clear sky


def test_public_types(base: Config, tmy_cfg: Config) -> None:
    for cfg in (base, tmy_cfg):
        src = make_pv_source(cfg)
        assert isinstance(src, PVSource)
        day = src.day(0)
        assert isinstance(day, PVDay)
        assert day.kw.shape == (cfg.time.steps_per_day,)
        assert day.kw.dtype == np.float64
        assert (day.kw >= 0).all() and np.isfinite(day.kw).all()
        assert day.weather_class in (1, 2, 3) and day.forecast_class in (1, 2, 3)
    assert tmy_path(base).is_file()
    with pytest.raises(ValueError):
        make_pv_source(base).day(-1)


def test_night_zero_and_peak_near_solar_noon(base: Config, tmy_cfg: Config) -> None:
    night = np.r_[0:24, 126:144]  # 00:00–04:00 and 21:00–24:00 local
    for d in (0, 10, 20):
        cs = clear_sky_kw(base, d)
        assert (cs[night] == 0).all()
        assert (make_pv_source(base).day(d).kw[night] == 0).all()
        assert (make_pv_source(tmy_cfg).day(d).kw[night] == 0).all()
        noon = solar_noon_local(base, d)
        assert noon.hour == 12 and 40 <= noon.minute <= 59  # ≈ 12:50 PDT in April, San Diego
        peak = pd.Timestamp(step_midpoints(base, d)[int(np.argmax(cs))]).tz_convert(LA)
        assert abs((peak - noon).total_seconds()) <= 30 * 60


def test_absolute_instants_across_dst() -> None:
    """Mar 8 2020 springs forward: the local clock time of the sun's peak moves by an hour."""
    cfg = make_config(epoch="2020-03-07T00:00:00-08:00")
    peak_h = [int(np.argmax(clear_sky_kw(cfg, d))) * STEP_H for d in (0, 2)]  # Mar 7 (PST), Mar 9 (PDT)
    assert 11.5 <= peak_h[0] <= 12.3
    assert peak_h[1] - peak_h[0] == pytest.approx(1.0, abs=0.2)


def test_clear_sky_matches_pvlib_directly(base: Config) -> None:
    pv = base.pv
    d, k = 3, 80
    t = step_midpoints(base, d)[k : k + 1]
    loc = pvlib.location.Location(pv.latitude, pv.longitude, altitude=pv.altitude_m)
    sp = loc.get_solarposition(t)
    cs = loc.get_clearsky(t, model="ineichen", solar_position=sp)
    poa = pvlib.irradiance.get_total_irradiance(
        pv.tilt_deg, pv.azimuth_deg, sp["apparent_zenith"], sp["azimuth"], cs["dni"], cs["ghi"], cs["dhi"]
    )["poa_global"].iloc[0]
    scale = pv.plant_size_kwp(base.fleet.n_evs) / 1000 * pv.performance_ratio
    # POA on its grid (common/model/pv.py: reproducible across machines): within half a quantum
    assert clear_sky_kw(base, d)[k] == pytest.approx(poa * scale, abs=0.5 * IRRADIANCE_QUANTUM_W_M2 * scale * 1.001)


def test_clear_sky_energy_plausible_and_linear(base: Config) -> None:
    kwp = base.pv.plant_size_kwp(base.fleet.n_evs)
    per_kwp = kwh(clear_sky_kw(base, 0)) / kwp  # 2020-04-01, San Diego
    assert 5.0 <= per_kwp <= 8.5
    double = make_config(plant_kwp=2 * kwp)
    np.testing.assert_allclose(clear_sky_kw(double, 0), 2 * clear_sky_kw(base, 0), rtol=1e-12)
    half_fleet = make_config(n_evs=base.fleet.n_evs // 2)
    np.testing.assert_allclose(clear_sky_kw(half_fleet, 0), 0.5 * clear_sky_kw(base, 0), rtol=1e-12)
    assert clear_sky_kw(base, 0).max() <= 1.1 * kwp


def test_output_never_exceeds_plant_rating(base: Config, tmy_cfg: Config) -> None:
    kwp = base.pv.plant_size_kwp(base.fleet.n_evs)
    for cfg in (base, tmy_cfg):
        src = make_pv_source(cfg)
        peak = max(src.day(d).kw.max() for d in range(61))  # the year's peak falls in these days (0.93 kWp)
        assert 0.5 * kwp < peak <= kwp  # the nameplate: the performance ratio (0.85) keeps even a cloud-edge
        # enhanced noon below it
    model = make_pv_source(base)
    for d in range(61):  # the model, step by step: at most its cloud enhancement (index 1.1) of clear sky
        assert np.all(model.day(d).kw <= 1.1 * clear_sky_kw(base, d) + 1e-9)


def test_kw_is_read_only(base: Config) -> None:
    day = make_pv_source(base).day(0)
    with pytest.raises(ValueError):
        day.kw[70] = 1.0
    cs = clear_sky_kw(base, 0)
    cs[70] = -1.0  # a fresh copy: the cache is untouched
    assert clear_sky_kw(base, 0)[70] > 0


# ---------------------------------------------------------------------------------------------
# Determinism


@pytest.mark.parametrize("source", ["model", "tmy"])
def test_same_seed_same_days_and_random_access(source: str) -> None:
    cfg = make_config(seed=7, source=source)
    a, b = make_pv_source(cfg), make_pv_source(cfg)
    for d in range(10):
        da, db = a.day(d), b.day(d)
        np.testing.assert_array_equal(da.kw, db.kw)
        assert (da.weather_class, da.forecast_class) == (db.weather_class, db.forecast_class)
    fresh = make_pv_source(make_config(seed=7, source=source)).day(5)  # days 0–4 never asked
    np.testing.assert_array_equal(fresh.kw, a.day(5).kw)
    assert (fresh.weather_class, fresh.forecast_class) == (a.day(5).weather_class, a.day(5).forecast_class)


def test_random_access_out_of_order() -> None:
    cfg = make_config(seed=3)
    forward = make_pv_source(cfg)
    seq = [forward.day(d).weather_class for d in range(40)]
    backward = make_pv_source(cfg)
    assert [backward.day(d).weather_class for d in reversed(range(40))][::-1] == seq


def test_different_seed_different_weather() -> None:
    a, b = make_pv_source(make_config(seed=0)), make_pv_source(make_config(seed=1))
    assert [a.day(d).weather_class for d in range(30)] != [b.day(d).weather_class for d in range(30)]
    assert not np.array_equal(a.day(0).kw, b.day(0).kw)  # same class on day 0, different noise


# ---------------------------------------------------------------------------------------------
# The "model" source


def test_day_zero_is_initial_class() -> None:
    for c in (1, 2, 3):
        for seed in range(5):
            assert make_pv_source(make_config(seed=seed, initial_class=c)).day(0).weather_class == c


def test_cloudy_days_have_less_energy(base: Config) -> None:
    src = make_pv_source(base)
    by_class: dict[int, list[float]] = {1: [], 2: [], 3: []}
    for d in range(120):
        day = src.day(d)
        by_class[day.weather_class].append(kwh(day.kw))
    means = {c: np.mean(v) for c, v in by_class.items()}
    assert all(len(v) >= 5 for v in by_class.values())
    assert means[1] < means[2] < means[3]
    # the class means scale clear sky: a cloudy day is about 0.3 of a clear one
    assert means[1] / means[3] == pytest.approx(0.30 / 0.97, abs=0.08)


def test_clear_sky_index_never_above_clip(base: Config) -> None:
    cfg = make_config(class_variability=(0.5, 0.5, 0.5), class_clear_sky_index=(0.5, 0.9, 1.0))
    src = make_pv_source(cfg)
    for d in range(20):
        cs = clear_sky_kw(cfg, d)
        kw = src.day(d).kw
        assert (kw <= 1.1 * cs + 1e-9).all()
        assert (kw >= 0).all()


def test_class_frequencies_match_stationary_distribution(base: Config) -> None:
    p = np.asarray(base.pv.transitions)
    w, v = np.linalg.eig(p.T)
    pi = np.real(v[:, np.argmin(np.abs(w - 1))])
    pi /= pi.sum()
    src = make_pv_source(base)
    n = 6000
    classes = np.array([src.weather_class(d) for d in range(n)])  # type: ignore[attr-defined]
    freq = np.bincount(classes, minlength=4)[1:] / n
    np.testing.assert_allclose(freq, pi, atol=0.03)
    # and the chain's transitions themselves
    prev, nxt = classes[:-1], classes[1:]
    for i in (1, 2, 3):
        row = np.bincount(nxt[prev == i], minlength=4)[1:] / (prev == i).sum()
        np.testing.assert_allclose(row, p[i - 1], atol=0.06)


def test_forecast_accuracy() -> None:
    src = make_pv_source(make_config(seed=11))
    days = [src.day(d) for d in range(400)]
    hits = np.mean([x.forecast_class == x.weather_class for x in days])
    assert hits == pytest.approx(0.8, abs=0.07)
    perfect = make_pv_source(make_config(seed=11, forecast_accuracy=1.0))
    assert all(perfect.day(d).forecast_class == perfect.day(d).weather_class for d in range(100))
    never = make_pv_source(make_config(seed=11, forecast_accuracy=0.0))
    wrong = [never.day(d) for d in range(100)]
    assert all(x.forecast_class != x.weather_class for x in wrong)
    assert {x.forecast_class for x in wrong} == {1, 2, 3}


def test_day_cost_is_small(base: Config, tmy_cfg: Config) -> None:
    for cfg in (base, tmy_cfg):
        src = make_pv_source(cfg)
        for d in range(16):
            src.day(d)  # warm the clear-sky blocks
        t0 = time.perf_counter()
        for d in range(16):
            src.day(d)
        assert (time.perf_counter() - t0) / 16 < 0.005


# ---------------------------------------------------------------------------------------------
# The "tmy" source


def epw_daily_ghi(epw: pd.DataFrame, month: int) -> pd.Series:
    return epw[epw["month"] == month].groupby("day")["ghi"].sum()


def test_tmy_energy_follows_epw_ghi(tmy_cfg: Config, epw: pd.DataFrame) -> None:
    src = make_pv_source(tmy_cfg)
    daily = epw_daily_ghi(epw, 4)
    best, worst = int(daily.idxmax()), int(daily.idxmin())  # day of April
    assert kwh(src.day(best - 1).kw) > 2 * kwh(src.day(worst - 1).kw)  # epoch = April 1
    energies = [kwh(src.day(d).kw) for d in range(30)]
    assert np.corrcoef(energies, daily.to_numpy())[0, 1] > 0.9


def test_tmy_matches_hand_computation(tmy_cfg: Config, epw: pd.DataFrame) -> None:
    pv = tmy_cfg.pv
    src = make_pv_source(tmy_cfg)
    d = 14  # 2020-04-15, a broken-cloud day: the two EPW hours differ a lot in DNI
    kw = src.day(d).kw
    loc = pvlib.location.Location(pv.latitude, pv.longitude, altitude=pv.altitude_m)
    scale = pv.plant_size_kwp(tmy_cfg.fleet.n_evs) * pv.performance_ratio / 1000

    def row(ts: pd.Timestamp) -> pd.Series:  # EPW row of the standard-time hour starting at ts
        sel = epw[(epw["month"] == ts.month) & (epw["day"] == ts.day) & (epw["hour"] == ts.hour + 1)]
        assert len(sel) == 1
        return sel.iloc[0]

    def model_kw(t: pd.Timestamp, ghi: float, dni: float, dhi: float) -> float:
        sp = loc.get_solarposition(pd.DatetimeIndex([t]))
        poa = pvlib.irradiance.get_total_irradiance(
            pv.tilt_deg, pv.azimuth_deg, sp["apparent_zenith"], sp["azimuth"], dni, ghi, dhi
        )["poa_global"].iloc[0]
        return float(poa) * scale

    # One step, exactly: 13:25 PDT = 12:25 PST lies between the centres of the EPW hours
    # 11:00–12:00 (label 12) and 12:00–13:00 (label 13), 95 % of the way to the latter.
    k = 80
    t = pd.Timestamp(step_midpoints(tmy_cfg, d)[k])
    std = t.tz_convert("Etc/GMT+8")
    assert (std.hour, std.minute) == (12, 25)
    c = std - pd.Timedelta(minutes=30)
    h0 = c.floor("h")
    w = (c - h0) / pd.Timedelta(hours=1)
    r0, r1 = row(h0), row(h0 + pd.Timedelta(hours=1))
    mix = {q: (1 - w) * float(r0[q]) + w * float(r1[q]) for q in ("ghi", "dni", "dhi")}
    assert kw[k] == pytest.approx(model_kw(t, mix["ghi"], mix["dni"], mix["dhi"]), rel=1e-6)

    # One hour of a clear day, roughly: the mean of its six steps is the EPW row at its centre.
    r = row(pd.Timestamp("2020-04-16 12:00", tz="Etc/GMT+8"))  # EPW 4/16 hour 13 = 13:00–14:00 PDT
    centre = pd.Timestamp("2020-04-16 12:30", tz="Etc/GMT+8").tz_convert("UTC")
    assert float(r["ghi"]) > 900
    hour_mean = src.day(15).kw[78:84].mean()
    assert hour_mean == pytest.approx(model_kw(centre, r["ghi"], r["dni"], r["dhi"]), rel=0.02)


def test_tmy_alignment_with_the_sun(tmy_cfg: Config) -> None:
    """EPW hours are labelled at their end: a shift by an hour would move the energy centroid."""
    src = make_pv_source(tmy_cfg)
    hours = (np.arange(tmy_cfg.time.steps_per_day) + 0.5) * STEP_H
    tmy = np.mean([src.day(d).kw for d in range(30)], axis=0)
    cs = np.mean([clear_sky_kw(tmy_cfg, d) for d in range(30)], axis=0)
    centroid = lambda x: float((x * hours).sum() / x.sum())  # noqa: E731
    assert abs(centroid(tmy) - centroid(cs)) < 0.25


def test_tmy_weather_classes_are_a_mix(tmy_cfg: Config) -> None:
    src = make_pv_source(tmy_cfg)
    days = [src.day(d) for d in range(61)]  # April–May
    counts = np.bincount([x.weather_class for x in days], minlength=4)[1:]
    assert (counts > 0).sum() >= 2
    assert counts[2] >= 20  # spring in San Diego is mostly clear
    by_class = {c: [kwh(x.kw) for x in days if x.weather_class == c] for c in (1, 2, 3) if counts[c - 1]}
    classes = sorted(by_class)
    assert np.mean(by_class[classes[0]]) < np.mean(by_class[classes[-1]])
    hits = np.mean([x.forecast_class == x.weather_class for x in days])
    assert 0.6 <= hits <= 0.95


def test_tmy_feb_29_reads_feb_28() -> None:
    cfg = make_config(source="tmy", epoch="2020-02-28T00:00:00-08:00")
    src = make_pv_source(cfg)
    feb28, feb29 = src.day(0), src.day(1)
    assert feb28.weather_class == feb29.weather_class
    assert kwh(feb29.kw) == pytest.approx(kwh(feb28.kw), rel=0.02)  # only the sun moved a day
    assert not np.array_equal(feb29.kw, src.day(2).kw)


# ---------------------------------------------------------------------------------------------
# Errors


def one_line_error(cfg: Config) -> str:
    with pytest.raises(PVDataError) as info:
        make_pv_source(cfg)
    msg = str(info.value)
    assert msg and "\n" not in msg
    return msg


def test_missing_tmy_file(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere.epw"
    msg = one_line_error(make_config(source="tmy", tmy_path=str(missing)))
    assert "not found" in msg and str(missing) in msg
    assert "is not a regular file" in one_line_error(make_config(source="tmy", tmy_path=str(tmp_path)))


@pytest.mark.parametrize(
    "content",
    [
        "this is not a weather file\n",
        "",
        "a,b,c\n1,2,3\n4,5,6\n",
    ],
)
def test_not_an_epw(tmp_path: Path, content: str) -> None:
    bad = tmp_path / "bad.epw"
    bad.write_text(content)
    msg = one_line_error(make_config(source="tmy", tmy_path=str(bad)))
    assert str(bad.resolve()) in msg


def test_binary_file_is_not_an_epw(tmp_path: Path) -> None:
    bad = tmp_path / "bad.epw"
    bad.write_bytes(bytes(range(256)) * 40)
    one_line_error(make_config(source="tmy", tmy_path=str(bad)))


def test_truncated_and_corrupt_epw(tmp_path: Path) -> None:
    lines = tmy_path(Config()).read_text().splitlines(keepends=True)
    short = tmp_path / "short.epw"
    short.write_text("".join(lines[:500]))
    assert "8760" in one_line_error(make_config(source="tmy", tmy_path=str(short)))
    fields = lines[8 + 2000].split(",")
    fields[13] = "9999"  # GHI missing-data code
    corrupt = tmp_path / "corrupt.epw"
    corrupt.write_text("".join([*lines[: 8 + 2000], ",".join(fields), *lines[8 + 2001 :]]))
    assert "GHI" in one_line_error(make_config(source="tmy", tmy_path=str(corrupt)))


def test_a_valid_copy_is_accepted(tmp_path: Path, tmy_cfg: Config) -> None:
    copy = tmp_path / "copy.epw"
    copy.write_bytes(tmy_path(Config()).read_bytes())
    day = make_pv_source(make_config(source="tmy", tmy_path=str(copy))).day(3)
    np.testing.assert_array_equal(day.kw, make_pv_source(tmy_cfg).day(3).kw)


def test_epoch_is_respected(base: Config) -> None:
    later = make_config(epoch=datetime(2020, 4, 11).isoformat() + "-07:00")
    np.testing.assert_allclose(clear_sky_kw(later, 0), clear_sky_kw(base, 10))
