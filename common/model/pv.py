"""PV generation for the PV-utilisation case (docs/design.md §4–5): one day of plant output at a time.

Why this module exists: case 2 rewards the fleet for soaking up PV, and the state carries the PV
of the past hour (I1) and a day-ahead weather class (I2). Every consumer — the in-process
simulator, the `pv_feed` service, the oracle — must see exactly the same kW curve for a given
config, seed and day, so the curve is built here, once, from named random streams and real sun
positions.

The plant: `plant_size_kwp` kWp on a fixed plane (`tilt_deg`, `azimuth_deg`);
kW = kWp × POA / 1000 × performance_ratio, where POA is the plane-of-array irradiance from
`pvlib.irradiance.get_total_irradiance` (isotropic sky, albedo 0.25) with pvlib's solar position
at the site. Step k of day d covers the absolute instants
[local_epoch + d days + k·δs, … + (k+1)·δs) (the day starts at the epoch's local wall-clock time of
that date; the steps then advance in absolute time), and its value is the irradiance at the step's
midpoint — checked against 30 sub-samples per step: under 1 W/m² apart, 0.0001 % in daily energy.

Two sources, picked by `config.pv.source`:

- "model": clear sky (pvlib Ineichen with the Linke turbidity climatology pvlib ships) times a
  clear-sky index. The day's weather class follows a Markov chain over days
  (`pv.transitions`); *our choice*: day 0's class is `initial_class` itself, and day d ≥ 1 is drawn
  from row `class(d-1)`. The classes are drawn sequentially from stream "weather" and cached, so
  `day(d)` is random-access and independent of call order. Within the day the index is the
  class mean plus AR(1) noise (spread `class_variability`, correlation time
  `variability_corr_min`) from stream ("pv_noise", d), clipped to [0, 1.1].
- "tmy": replays a typical meteorological year (EPW; the bundled San Diego TMY3 by default).
  EPW rows are hourly means over the hour *ending* at the labelled hour, in local standard time
  (the file's TZ); each row's GHI/DNI/DHI is placed at the centre of its hour and interpolated
  linearly to the step midpoints, taking for every instant the TMY row of the same month, day and
  standard-time hour (Feb 29 reads Feb 28). So the simulated local date reads the TMY day with the
  same month and day, aligned with the sun. Irradiance is zero while the sun is below the
  horizon. The day's weather class comes from its clear-sky index Σ GHI / Σ clear-sky GHI:
  > 0.8 → 3, > 0.5 → 2, else 1.

Both sources forecast the class day-ahead (I2) from stream ("forecast", d): the true class with
probability `forecast_accuracy`, otherwise one of the other two, uniformly.

Reproducible across machines: numpy computes the transcendental functions pvlib's solar position
and irradiance use (exp, log, arccos, arcsin, arctan, tan, …) with different code on different CPUs
(AVX-512 SVML kernels, or the C library's), so the same irradiance can differ in its last bits from
one machine to another — and a learner trained on PV differs from the first tree split the bits
flip. Every irradiance (W/m²) is therefore rounded, where it is computed, to a grid of
`IRRADIANCE_QUANTUM_W_M2` (1 mW/m², a millionth of a clear sky's peak, far below what any
pyranometer resolves), and the model's clear-sky index to `INDEX_QUANTUM`: a last-bit difference
moves a value across a grid boundary with a probability of about 10⁻⁹ per value, and everything
computed from the rounded values (kW = POA × kWp × PR / 1000, the day's class) is plain IEEE
arithmetic, the same everywhere.

Speed: solar position and clear sky are computed for blocks of `_BLOCK_DAYS` calendar days in one
vectorised pvlib call and cached (`functools.lru_cache`, keyed by the dates, the time grid and the
plant geometry — not the plant size, which only scales), so `day()` costs well under a
millisecond once the block is warm and a couple of milliseconds amortised when it is not.
"""

from __future__ import annotations

import math
import threading
import warnings
from dataclasses import dataclass
from datetime import date, datetime, time, timedelta
from functools import lru_cache
from pathlib import Path
from typing import Protocol, runtime_checkable
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd
import pvlib
from scipy.signal import lfilter

from common.model.bundled import TMY3_EPW
from common.model.config import Config, ConfigError
from common.model.rng import stream

__all__ = [
    "BUNDLED_TMY",
    "PVDataError",
    "PVDay",
    "PVSource",
    "clear_sky_kw",
    "make_pv_source",
    "tmy_path",
]

BUNDLED_TMY = TMY3_EPW.name

_BLOCK_DAYS = 8  # calendar days per vectorised solar-position/clear-sky computation
_INDEX_MAX = 1.1  # upper clip of the model's clear-sky index (cloud enhancement)
_CLEAR_THRESHOLD = 0.8  # TMY daily clear-sky index above which a day is class 3
_PARTLY_THRESHOLD = 0.5  # … above which a day is class 2
_MAX_IRRADIANCE = 2000.0  # W/m²; larger EPW values are missing-data codes (9999) or corrupt
IRRADIANCE_QUANTUM_W_M2 = 1e-3  # the grid of every irradiance (module doc: reproducible across machines)
INDEX_QUANTUM = 1e-6  # the grid of the model's clear-sky index and of the expected daily yield's index
_CUM_DAYS = np.array([0, 31, 59, 90, 120, 151, 181, 212, 243, 273, 304, 334])  # non-leap year


class PVDataError(ConfigError):
    """A TMY/EPW file is missing, unreadable or invalid; the message is one readable line."""


@dataclass(frozen=True)
class PVDay:
    """One simulated day of PV.

    `kw`: mean plant AC output over each simulation step [t, t+δs), kW, >= 0, read-only,
    shape (steps_per_day,). `weather_class`: the day's true class (3 clear, 2 partly cloudy,
    1 cloudy). `forecast_class`: the day-ahead forecast of the class (I2).
    """

    kw: np.ndarray
    weather_class: int
    forecast_class: int


@runtime_checkable
class PVSource(Protocol):
    def day(self, d: int) -> PVDay:
        """PV of simulated day `d` (0-based, counted from `config.time.local_epoch()`)."""
        ...


# --------------------------------------------------------------------------------------------
# Time grid and clear-sky geometry, cached per block of calendar days


@dataclass(frozen=True)
class _Site:
    latitude: float
    longitude: float
    altitude_m: float
    tilt_deg: float
    azimuth_deg: float


@dataclass(frozen=True)
class _Grid:
    """How simulated days map to instants: the zone, the local start time of a day, δs."""

    timezone: str
    start: time  # local wall-clock time at which every simulated day starts (naive)
    step_min: int
    steps: int


@dataclass(frozen=True)
class _Geometry:
    """A block of `_BLOCK_DAYS` days: step midpoints and clear-sky quantities, shape (B, S)."""

    unix_s: np.ndarray  # step midpoints, seconds since 1970-01-01 UTC (int64)
    zenith: np.ndarray  # apparent solar zenith, degrees
    azimuth: np.ndarray  # solar azimuth, degrees
    cs_ghi: np.ndarray  # clear-sky GHI, W/m²
    cs_poa: np.ndarray  # clear-sky plane-of-array irradiance, W/m²


def _site(config: Config) -> _Site:
    pv = config.pv
    return _Site(
        float(pv.latitude),
        float(pv.longitude),
        float(pv.altitude_m),
        float(pv.tilt_deg),
        float(pv.azimuth_deg),
    )


def _grid(config: Config) -> _Grid:
    epoch = config.time.local_epoch()
    return _Grid(config.time.timezone, epoch.time(), config.time.sim_step_min, config.time.steps_per_day)


def _locate(config: Config, d: int) -> tuple[int, int]:
    """(block, row within block) of simulated day d: by the local calendar date it starts on."""
    if d < 0:
        raise ValueError(f"day index must be >= 0, not {d}")
    start = config.time.local_epoch() + timedelta(days=int(d))  # wall-clock: local start time kept
    block, row = divmod(start.date().toordinal(), _BLOCK_DAYS)
    return block, row


def _on_grid(a: np.ndarray, quantum: float) -> np.ndarray:
    """`a` rounded to multiples of `quantum`: exact IEEE steps only (a division, a rint, a product), so
    inputs that differ in their last bits give the same values unless they straddle a grid boundary."""
    return np.rint(np.asarray(a, dtype=np.float64) / quantum) * quantum


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.flags.writeable = False
    return a


def _poa(site: _Site, zenith: np.ndarray, azimuth: np.ndarray, dni, ghi, dhi) -> np.ndarray:
    """Plane-of-array irradiance (W/m², >= 0, zero with the sun below the horizon)."""
    irr = pvlib.irradiance.get_total_irradiance(
        site.tilt_deg, site.azimuth_deg, zenith, azimuth, dni, ghi, dhi, model="isotropic"
    )
    poa = np.nan_to_num(np.asarray(irr["poa_global"], dtype=np.float64), nan=0.0)
    return _on_grid(np.where(zenith < 90.0, np.clip(poa, 0.0, None), 0.0), IRRADIANCE_QUANTUM_W_M2)


@lru_cache(maxsize=512)
def _geometry(site: _Site, grid: _Grid, block: int) -> _Geometry:
    zone = ZoneInfo(grid.timezone)
    dates = [date.fromordinal(block * _BLOCK_DAYS + i) for i in range(_BLOCK_DAYS)]
    starts = np.array(
        [int(datetime.combine(day, grid.start, tzinfo=zone).timestamp()) for day in dates], dtype=np.int64
    )
    half = grid.step_min * 30
    offsets = np.arange(grid.steps, dtype=np.int64) * grid.step_min * 60 + half
    unix_s = starts[:, None] + offsets[None, :]
    times = pd.DatetimeIndex(pd.to_datetime(unix_s.ravel(), unit="s", utc=True))
    loc = pvlib.location.Location(site.latitude, site.longitude, tz="UTC", altitude=site.altitude_m)
    with warnings.catch_warnings():  # pvlib 0.16 still calls DatetimeIndex.dayofyear (pandas 3)
        warnings.filterwarnings("ignore", message=r".*dayofyear is deprecated")
        sp = loc.get_solarposition(times)
        cs = loc.get_clearsky(times, model="ineichen", solar_position=sp)
    zen = sp["apparent_zenith"].to_numpy(dtype=np.float64)
    azi = sp["azimuth"].to_numpy(dtype=np.float64)
    up = zen < 90.0
    ghi = np.where(up, np.nan_to_num(cs["ghi"].to_numpy(dtype=np.float64)), 0.0)
    dni = np.where(up, np.nan_to_num(cs["dni"].to_numpy(dtype=np.float64)), 0.0)
    dhi = np.where(up, np.nan_to_num(cs["dhi"].to_numpy(dtype=np.float64)), 0.0)
    poa = _poa(site, zen, azi, dni, ghi, dhi)
    shape = unix_s.shape
    return _Geometry(
        unix_s=_frozen(unix_s),
        zenith=_frozen(zen.reshape(shape)),
        azimuth=_frozen(azi.reshape(shape)),
        cs_ghi=_frozen(_on_grid(np.clip(ghi, 0.0, None), IRRADIANCE_QUANTUM_W_M2).reshape(shape)),
        cs_poa=_frozen(poa.reshape(shape)),
    )


def _plant_scale(config: Config) -> float:
    """kW per (W/m² of POA): kWp × PR / 1000."""
    return config.pv.plant_size_kwp(config.fleet.n_evs) * config.pv.performance_ratio / 1000.0


def clear_sky_kw(config: Config, d: int) -> np.ndarray:
    """Plant output (kW) of simulated day d under clear sky, shape (steps_per_day,)."""
    block, row = _locate(config, d)
    geom = _geometry(_site(config), _grid(config), block)
    return geom.cs_poa[row] * _plant_scale(config)


def _forecast(config: Config, d: int, true_class: int) -> int:
    rng = stream(config.seed, "forecast", d)
    if rng.random() < config.pv.forecast_accuracy:
        return true_class
    others = [c for c in (1, 2, 3) if c != true_class]
    return others[int(rng.integers(2))]


# --------------------------------------------------------------------------------------------
# "model": clear sky × Markov weather class × AR(1) intraday index


class _ModelSource:
    """Clear sky × a clear-sky index driven by a daily Markov weather chain."""

    _CHUNK = 256  # uniforms drawn from the weather stream at a time (fixed, so order-independent)

    def __init__(self, config: Config) -> None:
        self._config = config
        pv = config.pv
        self._cum = np.cumsum(np.asarray(pv.transitions, dtype=np.float64), axis=1)
        self._rng = stream(config.seed, "weather")
        self._uniforms = np.empty(0)
        self._classes: list[int] = [int(pv.initial_class)]
        self._lock = threading.Lock()
        self._phi = math.exp(-config.time.sim_step_min / pv.variability_corr_min)

    def weather_class(self, d: int) -> int:
        """The true weather class of day d (cheap: no irradiance is computed)."""
        if d < 0:
            raise ValueError(f"day index must be >= 0, not {d}")
        with self._lock:
            while len(self._classes) <= d:
                i = len(self._classes)  # day i uses uniform i-1
                while len(self._uniforms) < i:
                    self._uniforms = np.concatenate([self._uniforms, self._rng.random(self._CHUNK)])
                row = self._cum[self._classes[-1] - 1]
                k = min(int(np.searchsorted(row, self._uniforms[i - 1], side="right")), 2)
                self._classes.append(k + 1)
            return self._classes[d]

    def clear_sky_index(self, d: int, weather_class: int) -> np.ndarray:
        pv = self._config.pv
        n = self._config.time.steps_per_day
        mean = pv.class_clear_sky_index[weather_class - 1]
        sd = pv.class_variability[weather_class - 1]
        eps = stream(self._config.seed, "pv_noise", d).standard_normal(n)
        x = np.empty(n)
        x[0] = sd * eps[0]  # stationary start
        if n > 1:
            b, a = [sd * math.sqrt(1.0 - self._phi**2)], [1.0, -self._phi]
            x[1:], _ = lfilter(b, a, eps[1:], zi=[self._phi * x[0]])
        return _on_grid(np.clip(mean + x, 0.0, _INDEX_MAX), INDEX_QUANTUM)

    def day(self, d: int) -> PVDay:
        wc = self.weather_class(d)
        kw = clear_sky_kw(self._config, d) * self.clear_sky_index(d, wc)
        return PVDay(kw=_frozen(kw), weather_class=wc, forecast_class=_forecast(self._config, d, wc))


# --------------------------------------------------------------------------------------------
# "tmy": replay of an EPW typical meteorological year


@dataclass(frozen=True)
class _TMY:
    ghi: np.ndarray  # (8760,) W/m², row = (non-leap day of year − 1) × 24 + (EPW hour − 1)
    dni: np.ndarray
    dhi: np.ndarray
    tz_offset_s: int  # the file's standard-time offset from UTC, seconds


def tmy_path(config: Config) -> Path:
    """The EPW file the "tmy" source replays: `pv.tmy_path`, or the bundled San Diego TMY3."""
    if config.pv.tmy_path is not None:
        return Path(config.pv.tmy_path).expanduser()
    return TMY3_EPW


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _file_key(path: Path) -> tuple[str, int, int]:
    try:
        st = path.stat()
    except FileNotFoundError:
        raise PVDataError(f"TMY weather file not found: {path}") from None
    except OSError as exc:
        raise PVDataError(f"cannot read TMY weather file {path}: {exc.strerror or exc}") from None
    if not path.is_file():
        raise PVDataError(f"TMY weather file {path} is not a regular file")
    return str(path.resolve()), st.st_mtime_ns, st.st_size


@lru_cache(maxsize=8)
def _read_tmy(key: tuple[str, int, int]) -> _TMY:
    path = key[0]
    try:
        data, meta = pvlib.iotools.read_epw(path)
    except Exception as exc:  # pandas/parse/decode errors of a file that is not an EPW
        raise PVDataError(f"{path} is not a readable EPW weather file: {_first_line(exc)}") from None
    try:
        tz = float(meta["TZ"])
        month = data["month"].to_numpy(dtype=np.int64)
        day = data["day"].to_numpy(dtype=np.int64)
        hour = data["hour"].to_numpy(dtype=np.int64)
        cols = {c: data[c].to_numpy(dtype=np.float64) for c in ("ghi", "dni", "dhi")}
    except (KeyError, TypeError, ValueError) as exc:
        raise PVDataError(f"{path} is not a valid EPW weather file: {_first_line(exc)}") from None
    if not -12.0 <= tz <= 14.0:
        raise PVDataError(f"{path}: EPW time zone {tz:g} h is out of range")
    keep = ~((month == 2) & (day == 29))  # a leap-year file: drop Feb 29, it is read as Feb 28
    month, day, hour = month[keep], day[keep], hour[keep]
    cols = {c: v[keep] for c, v in cols.items()}
    if len(month) != 8760:
        raise PVDataError(f"{path}: an EPW year needs 8760 hourly rows, found {len(month)}")
    if month.min() < 1 or month.max() > 12 or hour.min() < 1 or hour.max() > 24:
        raise PVDataError(f"{path}: EPW month/hour fields out of range")
    rows = (_CUM_DAYS[month - 1] + day - 1) * 24 + hour - 1
    if day.min() < 1 or np.unique(rows).size != 8760 or rows.min() != 0 or rows.max() != 8759:
        raise PVDataError(f"{path}: EPW rows do not cover every hour of a year exactly once")
    out = {}
    for c, v in cols.items():
        bad = ~np.isfinite(v) | (v < 0) | (v > _MAX_IRRADIANCE)
        if bad.any():
            i = int(np.argmax(bad))
            raise PVDataError(
                f"{path}: invalid or missing {c.upper()} ({v[i]:g} W/m²) on {month[i]}/{day[i]}"
                f" hour {hour[i]}, and {int(bad.sum()) - 1} more rows"
            )
        table = np.empty(8760)
        table[rows] = v
        out[c] = _frozen(table)
    return _TMY(out["ghi"], out["dni"], out["dhi"], round(tz * 3600))


def _tmy_rows(hours: np.ndarray) -> np.ndarray:
    """TMY row of each standard-time hour (hours since 1970-01-01 00:00 standard time)."""
    days = (hours // 24).astype("datetime64[D]")
    months = days.astype("datetime64[M]")
    m0 = months.astype(np.int64) % 12  # 0-based month
    dom0 = (days - months.astype("datetime64[D]")).astype(np.int64)  # 0-based day of month
    dom0 = np.where((m0 == 1) & (dom0 == 28), 27, dom0)  # Feb 29 → Feb 28
    return (_CUM_DAYS[m0] + dom0) * 24 + hours % 24


@lru_cache(maxsize=512)
def _tmy_block(
    key: tuple[str, int, int], site: _Site, grid: _Grid, block: int
) -> tuple[np.ndarray, np.ndarray]:
    """(POA, GHI) of the TMY replay over one block of days, W/m², shape (B, S)."""
    tmy = _read_tmy(key)
    geom = _geometry(site, grid, block)
    # Hour h (standard time) holds the mean over [h, h+1): its value sits at h + 30 min.
    c = (geom.unix_s.ravel() + tmy.tz_offset_s - 1800) / 3600.0
    h0 = np.floor(c).astype(np.int64)
    w = c - h0
    r0, r1 = _tmy_rows(h0), _tmy_rows(h0 + 1)
    zen = geom.zenith.ravel()
    up = zen < 90.0

    def interp(v: np.ndarray) -> np.ndarray:
        return np.where(up, (1.0 - w) * v[r0] + w * v[r1], 0.0)

    ghi, dni, dhi = interp(tmy.ghi), interp(tmy.dni), interp(tmy.dhi)
    poa = _poa(site, zen, geom.azimuth.ravel(), dni, ghi, dhi)
    ghi = _on_grid(ghi, IRRADIANCE_QUANTUM_W_M2)
    shape = geom.unix_s.shape
    return _frozen(poa.reshape(shape)), _frozen(ghi.reshape(shape))


def _classify(daily_index: float) -> int:
    if daily_index > _CLEAR_THRESHOLD:
        return 3
    if daily_index > _PARTLY_THRESHOLD:
        return 2
    return 1


class _TMYSource:
    """Replay of an EPW year, day by day, by calendar month and day."""

    def __init__(self, config: Config) -> None:
        self._config = config
        self._key = _file_key(tmy_path(config))
        _read_tmy(self._key)  # read and validate now: a bad file fails at start-up, not mid-run

    def day(self, d: int) -> PVDay:
        cfg = self._config
        block, row = _locate(cfg, d)
        site, grid = _site(cfg), _grid(cfg)
        poa, ghi = _tmy_block(self._key, site, grid, block)
        cs_ghi = _geometry(site, grid, block).cs_ghi[row]
        total_cs = float(cs_ghi.sum())
        wc = _classify(float(ghi[row].sum()) / total_cs if total_cs > 0 else 0.0)
        kw = poa[row] * _plant_scale(cfg)
        return PVDay(kw=_frozen(kw), weather_class=wc, forecast_class=_forecast(cfg, d, wc))


def make_pv_source(config: Config) -> PVSource:
    """The PV source `config.pv.source` names: "model" or "tmy" (the latter reads its EPW now)."""
    if config.pv.source == "model":
        return _ModelSource(config)
    if config.pv.source == "tmy":
        return _TMYSource(config)
    raise ValueError(f"unknown PV source {config.pv.source!r}")  # unreachable under Config validation


def expected_daily_kwh_per_kwp(config: Config, days: range) -> float:
    """The mean daily energy of one kWp of the configured plant over local days `days` (from 0), expected:
    clear sky × the weather chain's long-run clear-sky index (`model`, its stationary mix of classes), or the
    typical year's own days (`tmy`). What sizing a plant to a demand reads (common/model/dayahead.py)."""
    if not days:
        return 0.0
    pv = config.pv
    step_h = config.time.sim_step_min / 60.0
    one_kwp = config.pv.model_copy(update={"plant_kwp": 1.0})
    cfg = config.model_copy(update={"pv": one_kwp})
    if pv.source == "tmy":
        source = make_pv_source(cfg)
        return float(np.mean([source.day(d).kw.sum() * step_h for d in days]))
    p = np.asarray(pv.transitions, dtype=np.float64)
    w, v = np.linalg.eig(p.T)
    pi = np.abs(np.real(v[:, int(np.argmin(np.abs(w - 1.0)))]))
    # LAPACK's eigenvectors differ in their last bits with the BLAS kernels of the CPU: the index on its grid.
    index = float(_on_grid(pi @ np.asarray(pv.class_clear_sky_index) / pi.sum(), INDEX_QUANTUM))
    return float(np.mean([clear_sky_kw(cfg, d).sum() * step_h for d in days])) * index
