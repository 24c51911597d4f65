"""The one configuration model of evfleet.

Every parameter of the design (docs/design.md §2–5) lives here with the paper's value as its
default. Services, the simulator and the CLI all read the same `Config`; a config file
(TOML or JSON) overrides any subset of it.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from datetime import date, datetime, timedelta
from enum import StrEnum
from functools import lru_cache
from pathlib import Path
from typing import Literal
from zoneinfo import ZoneInfo

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    field_validator,
    model_serializer,
    model_validator,
)

from common.model.openadr import OpenADRConfig
from common.model.validation import first_error

MINUTES_PER_DAY = 1440


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message is one readable line."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Case(StrEnum):
    """The paper's three objectives: case 0, case 1 and case 2."""

    load = "load"
    ramp = "ramp"
    pv = "pv"


DEFAULT_TIMEZONE = "America/Los_Angeles"


class TimeConfig(_Model):
    """Simulated time: steps and the calendar it maps to (docs/design.md §2)."""

    epoch: datetime = Field(
        default=datetime(2020, 4, 1, 0, 0, tzinfo=ZoneInfo(DEFAULT_TIMEZONE)),
        description="Local midnight at which simulated day 0 starts (an epoch without an offset is read in "
                    "`timezone`; left out, it is 2020-04-01 00:00 there).",
    )
    timezone: str = Field(default=DEFAULT_TIMEZONE, description="IANA zone of the site (zoneinfo, with DST).")
    sim_step_min: int = Field(default=10, gt=0, description="Simulation step δs in minutes.")
    control_step_min: int = Field(default=20, gt=0, description="Control step δc in minutes.")

    @model_validator(mode="before")
    @classmethod
    def _epoch_in_the_site_zone(cls, data: object) -> object:
        # A site elsewhere that names only its zone starts at 2020-04-01 00:00 *there*, not at
        # Los Angeles' midnight read in its zone (which would start every day at 09:00 in Berlin).
        if isinstance(data, dict) and "epoch" not in data and data.get("timezone") not in (None, DEFAULT_TIMEZONE):
            try:
                zone = ZoneInfo(str(data["timezone"]))
            except Exception:  # the field validator says why
                return data
            data = {**data, "epoch": datetime(2020, 4, 1, 0, 0, tzinfo=zone)}
        return data

    @field_validator("timezone")
    @classmethod
    def _known_zone(cls, v: str) -> str:
        try:
            ZoneInfo(v)
        except Exception as exc:  # ZoneInfoNotFoundError, ValueError on odd strings
            raise ValueError(f"unknown time zone {v!r}") from exc
        return v

    @model_validator(mode="after")
    def _steps_fit(self) -> TimeConfig:
        if MINUTES_PER_DAY % self.sim_step_min:
            raise ValueError("sim_step_min must divide 1440")
        if self.control_step_min % self.sim_step_min:
            raise ValueError("control_step_min must be a multiple of sim_step_min")
        if MINUTES_PER_DAY % self.control_step_min:
            raise ValueError("control_step_min must divide 1440")
        return self

    @property
    def steps_per_day(self) -> int:
        return MINUTES_PER_DAY // self.sim_step_min

    @property
    def steps_per_control(self) -> int:
        return self.control_step_min // self.sim_step_min

    @property
    def controls_per_day(self) -> int:
        return MINUTES_PER_DAY // self.control_step_min

    def local_epoch(self) -> datetime:
        """The epoch as an aware datetime in the site's zone (naive epochs are read as local)."""
        zone = ZoneInfo(self.timezone)
        if self.epoch.tzinfo is None:
            return self.epoch.replace(tzinfo=zone)
        return self.epoch.astimezone(zone)

    def calendar(self) -> Calendar:
        """The site's calendar of this time configuration (one per configuration, cached)."""
        return _calendar(self)


class Calendar:
    """Simulated minutes ↔ the site's local days and wall-clock time, with daylight saving (docs/design.md §2).

    Simulated minute `m` is the instant `epoch + 60 m` seconds: steps are real intervals of time.
    Local day `d` starts at the epoch's wall-clock time (midnight) on the epoch's date + `d` days in
    `time.timezone` (zoneinfo), so a day across a switch is 23 or 25 hours long (138 or 150 steps of
    10 minutes in Los Angeles), and the minute of the day is the local wall-clock time. Within a run
    that crosses no switch, day `d` is minutes [1440 d, 1440 (d + 1)) and its minute of the day is
    `m − 1440 d`: exactly the fixed offset of the epoch.
    """

    def __init__(self, time: TimeConfig) -> None:
        local = time.local_epoch()
        self.zone = ZoneInfo(time.timezone)
        self.epoch_s = local.timestamp()
        self.step_min = time.sim_step_min
        self.steps_per_control = time.steps_per_control
        self.steps_per_day = time.steps_per_day
        self._date = local.date()
        self._start = local.time().replace(tzinfo=None)  # the wall-clock time every day starts at
        self._start_wall = self._start.hour * 60 + self._start.minute + self._start.second / 60.0
        self._starts: dict[int, int] = {}
        self._local_steps: dict[int, np.ndarray] = {}

    def day_start_min(self, d: int) -> int:
        """Simulated minute at which local day `d` starts."""
        start = self._starts.get(d)
        if start is None:
            local = datetime.combine(self._date + timedelta(days=int(d)), self._start, tzinfo=self.zone)
            start = self._starts[d] = round((local.timestamp() - self.epoch_s) / 60.0)
        return start

    def date_of(self, d: int) -> date:
        """The local calendar date of day `d`."""
        return self._date + timedelta(days=int(d))

    def day_minutes(self, d: int) -> int:
        """Length of local day `d` in minutes (1440, or 1380 / 1500 across a one-hour switch)."""
        return self.day_start_min(d + 1) - self.day_start_min(d)

    def steps_in_day(self, d: int) -> int:
        """Simulation steps of local day `d` (steps_per_day except across a switch)."""
        minutes = self.day_minutes(d)
        steps, rest = divmod(minutes, self.step_min)
        if rest or steps % self.steps_per_control:
            raise ConfigError(f"local day {d} ({self._date + timedelta(days=int(d))}, {self.zone.key}) lasts "
                              f"{minutes} min: not a whole number of control steps of "
                              f"{self.step_min * self.steps_per_control} min")
        return steps

    def day_start_step(self, d: int) -> int:
        """Absolute simulation step at which local day `d` starts (the run of `d` days has this many steps)."""
        if d > 0:
            self.steps_in_day(d - 1)  # a day that is not whole steps long is refused, not rounded
        return self.day_start_min(d) // self.step_min

    def day_of_min(self, m: float) -> int:
        """The local day containing simulated minute `m`."""
        d = int(m // 1440)
        while m < self.day_start_min(d):
            d -= 1
        while m >= self.day_start_min(d + 1):
            d += 1
        return d

    def day_step(self, k: int) -> tuple[int, int]:
        """(local day, step within that day) of absolute simulation step `k`."""
        m = k * self.step_min
        d = self.day_of_min(m)
        return d, (m - self.day_start_min(d)) // self.step_min

    def minute_of_day(self, m: float) -> float:
        """Local wall-clock minutes since the day's start at simulated minute `m` (the state's `t`)."""
        d = self.day_of_min(m)
        if self.day_minutes(d) == 1440:  # no switch inside the day: the fixed offset, exactly
            return float(m - self.day_start_min(d))
        local = datetime.fromtimestamp(self.epoch_s + 60.0 * m, self.zone)
        wall = local.hour * 60 + local.minute + (local.second + local.microsecond / 1e6) / 60.0
        return float((wall - self._start_wall) % 1440)

    def local_steps(self, d: int) -> np.ndarray:
        """For each step of day `d`, its wall-clock step of a 24-hour day: what a curve defined on local time
        (the purchased blocks) reads. The identity except across a switch (an hour skipped or read twice)."""
        out = self._local_steps.get(d)
        if out is None:
            n = self.steps_in_day(d)
            if n == self.steps_per_day:
                out = np.arange(n)
            else:
                start = self.day_start_min(d)
                out = np.array([int(self.minute_of_day(start + i * self.step_min) // self.step_min)
                                for i in range(n)])
            out.flags.writeable = False
            self._local_steps[d] = out
        return out

    def fit_day(self, values: np.ndarray, d: int) -> np.ndarray:
        """A day of per-step values in absolute time from the day's start (24 hours, as the PV model gives
        them) fitted to day `d`'s steps: cut after 23 hours, padded with zeros to 25 (the extra hour is
        local 23:00–24:00, night for the sun)."""
        n = self.steps_in_day(d)
        v = np.asarray(values, dtype=np.float64)
        if n <= v.size:
            return v[:n]
        return np.concatenate([v, np.zeros(n - v.size)])

    def local_to_min(self, d: int, wall_min: np.ndarray) -> np.ndarray:
        """Simulated minutes of wall-clock times (minutes after the day's start) on day `d`. A wall time the
        switch skips is read with the offset before it (02:30 on the spring switch is 03:30)."""
        start = self.day_start_min(d)
        wall = np.asarray(wall_min)
        if self.day_minutes(d) == 1440:  # no switch inside the day: a fixed offset from its start
            return start + wall
        base = datetime.combine(self._date + timedelta(days=int(d)), self._start)
        out = [round(((base + timedelta(minutes=int(w))).replace(tzinfo=self.zone).timestamp() - self.epoch_s) / 60.0)
               for w in wall.tolist()]
        return np.asarray(out, dtype=wall.dtype)


@lru_cache(maxsize=32)
def _calendar(time: TimeConfig) -> Calendar:
    return Calendar(time)


class ChargerType(_Model):
    """One kind of station of a mixed simulated fleet (docs/design.md §9.3)."""

    share: float = Field(gt=0, le=1, description="Share of the fleet's EVs on this kind of station.")
    max_power_kw: float = Field(gt=0)
    min_power_kw: float = Field(default=0.0, ge=0, description="The least a modulating station delivers "
                                "when it charges (IEC 61851: 6 A, 1.4 kW on one phase, 4.1 kW on three).")
    modulating: bool = Field(default=False, description="Follows a kW limit; on/off stations charge at max or not.")

    @model_validator(mode="after")
    def _min_below_max(self) -> ChargerType:
        if self.min_power_kw > self.max_power_kw:
            raise ValueError("min_power_kw must not exceed max_power_kw")
        return self


class FleetConfig(_Model):
    """The EVs (docs/design.md §3): size, battery and charger."""

    n_evs: int = Field(default=100, gt=0, le=1_000_000)
    battery_kwh: float = Field(default=16.67, gt=0)
    charge_power_kw: float = Field(default=5.0, gt=0, description="On/off charging power.")
    chargers: tuple[ChargerType, ...] = Field(
        default=(), description="A mixed fleet: station kinds and their shares (summing to 1), one drawn per EV; "
                                "empty: every EV on an on/off station of `charge_power_kw` (the paper's fleet).")

    # A second fleet source: recorded sessions replayed (docs/design.md §9.6, common/model/sessions.py).
    source: Literal["commute", "sessions"] = Field(
        default="commute", description="'commute': the paper's synthetic commuters; 'sessions': replay the "
                                       "recorded charging sessions of `sessions_file` (one EV slot per station).")
    sessions_file: Path | None = Field(default=None, description="ACN-Data sessions: the CSV(.gz) of the bundled "
                                       "Caltech file or the site's JSON export (`_items`).")
    sessions_start: date | None = Field(default=None, description="First local day replayed (day 0, the epoch); "
                                        "None: the file's first day.")
    station_power_kw: dict[str, float] = Field(default_factory=dict, description="Sessions: kW of a station by "
                                               "its id; a station not listed charges at `charge_power_kw`.")
    sessions_default_kwh: float = Field(default=10.0, gt=0, le=1e4, description="Sessions: the request of a "
                                        "session without a user input (its departure: `site.default_stay_h`).")
    sessions_reference: Literal["day_ahead", "declared"] = Field(
        default="day_ahead", description="Sessions: the load and ramp curves. 'day_ahead': bought the day before "
        "from the site's earlier days (docs/design.md §9.7); 'declared': each day's own declared requests on the "
        "case's shape (what no operator knows the day before).")
    sessions_history_days: int = Field(default=28, ge=1, le=366, description="Sessions: the day-ahead curve and "
                                       "the PV plant read the site's days within this many days before.")
    sessions_profile: Literal["at_once", "stay"] = Field(
        default="at_once", description="Sessions: where the day-ahead curve puts an earlier stay's energy. "
        "'at_once': where the site's meter read it with the stay charged at once at its station's power; "
        "'stay': spread evenly over the stay (docs/design.md §9.7).")

    @model_validator(mode="after")
    def _shares(self) -> FleetConfig:
        total = sum(c.share for c in self.chargers)
        if self.chargers and abs(total - 1.0) > 1e-6:
            raise ValueError(f"charger shares must sum to 1, not {total:g}")
        return self

    @model_validator(mode="after")
    def _sessions_named(self) -> FleetConfig:
        if self.source == "sessions" and self.sessions_file is None:
            raise ValueError("source = 'sessions' needs sessions_file")
        bad = [k for k, v in self.station_power_kw.items() if not 0 < v <= 1e4]
        if bad:
            raise ValueError(f"station_power_kw[{bad[0]!r}] must be in (0, 1e4] kW")
        return self


class SiteConfig(_Model):
    """What the aggregator assumes where a real station cannot tell (docs/design.md §9)."""

    default_stay_h: float = Field(default=8.0, gt=0, le=168, description="A plugged EV that declares no "
                                  "departure is taken to leave this long after it was first seen plugged.")
    energy_to_full: Literal["battery", "need"] = Field(
        default="battery", description="An EV whose station does not know its energy to full: 'battery' assumes "
                                       "an empty battery of `battery_kwh` (at least its declared need), 'need' "
                                       "exactly its declared need.")
    battery_kwh: float | None = Field(default=None, gt=0, description="The battery the 'battery' fallback "
                                      "assumes; None: fleet.battery_kwh.")
    clock_skew_s: float | None = Field(default=None, gt=0, description="How far ahead of the aggregator's clock a "
                                       "message may be stamped before it is `future`; None: two control steps.")
    max_kw: float | None = Field(default=None, gt=0, le=1e9, description="The site's connection or transformer "
                                 "limit, kW: the dispatched EVs' power never exceeds it (docs/design.md §3.4); "
                                 "None: no limit.")

    @model_serializer(mode="wrap")
    def _without_unset_limit(self, handler: SerializerFunctionWrapHandler) -> object:
        # A site without a limit dumps as it did before the limit existed: the same summary.json bytes and
        # the same configuration digest (models trained on it stay valid).
        data = handler(self)
        if self.max_kw is None and isinstance(data, dict):
            data.pop("max_kw", None)
        return data

    def fallback_battery_kwh(self, fleet: FleetConfig) -> float:
        return self.battery_kwh if self.battery_kwh is not None else fleet.battery_kwh


class CommuteConfig(_Model):
    """Home → work → home commute of every EV (docs/design.md §3, our choice)."""

    home_departure_mean_h: float = Field(default=7.5, ge=0, lt=24)
    home_departure_sd_h: float = Field(default=0.75, ge=0, description="Spread of per-EV means.")
    work_departure_mean_h: float = Field(default=17.0, ge=0, lt=24)
    work_departure_sd_h: float = Field(default=0.75, ge=0, description="Spread of per-EV means.")
    daily_sd_h: float = Field(default=0.25, ge=0, description="Day-to-day spread around an EV's mean.")
    trip_min_range: tuple[float, float] = Field(default=(15.0, 60.0), description="One-way trip, minutes.")
    trip_kwh_range: tuple[float, float] = Field(default=(1.5, 4.5), description="One-way trip energy, kWh.")
    energy_noise_sd: float = Field(default=0.1, ge=0, lt=0.5, description="Daily energy factor ~ N(1, sd).")
    home_target_soc: float = Field(default=1.0, gt=0, le=1)
    work_target_margin: float = Field(
        default=0.10, ge=0, le=1, description="Work target = SOC needed to get home + this margin."
    )
    # Declared against real departures at work (docs/design.md §9.6; `evfleet calibrate --fit` fits them to
    # recorded sessions). The paper's drivers leave exactly when they declared: 0 and 0.
    declared_error_mean_h: float = Field(default=0.0, ge=-12, le=12, description="Mean of real − declared work "
                                         "departure, hours (> 0: drivers stay longer than they declared).")
    declared_error_sd_h: float = Field(default=0.0, ge=0, le=12, description="Its day-to-day spread per driver.")

    @field_validator("trip_min_range", "trip_kwh_range")
    @classmethod
    def _ordered_range(cls, v: tuple[float, float]) -> tuple[float, float]:
        lo, hi = v
        if not 0 < lo <= hi:
            raise ValueError("range must satisfy 0 < low <= high")
        return v

    @model_validator(mode="after")
    def _work_after_home(self) -> CommuteConfig:
        if self.work_departure_mean_h <= self.home_departure_mean_h:
            raise ValueError("work_departure_mean_h must be later than home_departure_mean_h")
        return self


class Block(_Model):
    """A share of the day's energy spread evenly over [start_h, end_h)."""

    start_h: float = Field(ge=0, lt=24)
    end_h: float = Field(gt=0, le=24)
    share: float = Field(ge=0, le=1)

    @model_validator(mode="after")
    def _ordered(self) -> Block:
        if self.end_h <= self.start_h:
            raise ValueError("end_h must be later than start_h")
        return self


def _default_blocks() -> tuple[Block, ...]:
    return (
        Block(start_h=0, end_h=6, share=0.40),
        Block(start_h=9, end_h=16, share=0.45),
        Block(start_h=19, end_h=23, share=0.15),
    )


class LoadCaseConfig(_Model):
    """Case 0: purchased energy blocks, as shares of the fleet's expected daily energy."""

    blocks: tuple[Block, ...] = Field(default_factory=_default_blocks)

    @model_validator(mode="after")
    def _shares(self) -> LoadCaseConfig:
        total = sum(b.share for b in self.blocks)
        if abs(total - 1.0) > 1e-6:
            raise ValueError(f"block shares must sum to 1, not {total:g}")
        return self


class RampCaseConfig(_Model):
    """Case 1: one flat level all day except a window where it drops to a fraction of it."""

    drop_start_h: float = Field(default=17.0, ge=0, lt=24)
    drop_end_h: float = Field(default=21.0, gt=0, le=24)
    drop_fraction: float = Field(default=0.10, ge=0, le=1)

    @model_validator(mode="after")
    def _ordered(self) -> RampCaseConfig:
        if self.drop_end_h <= self.drop_start_h:
            raise ValueError("drop_end_h must be later than drop_start_h")
        return self


def _default_transitions() -> tuple[tuple[float, float, float], ...]:
    # Rows/columns ordered cloudy, partly cloudy, clear. Coastal southern California in spring:
    # mostly clear, with spells of marine layer; a clear day is most often followed by another.
    return ((0.40, 0.35, 0.25), (0.20, 0.40, 0.40), (0.05, 0.20, 0.75))


class PVConfig(_Model):
    """The PV plant and where its generation comes from (docs/design.md §4–5, issue 2 item 4)."""

    source: Literal["model", "tmy"] = Field(
        default="model", description="'model': clear-sky × weather Markov chain; 'tmy': replay the TMY3 year."
    )
    latitude: float = Field(default=32.58, ge=-90, le=90)
    longitude: float = Field(default=-116.98, ge=-180, le=180)
    altitude_m: float = Field(default=159.0)
    kwp_per_ev: float = Field(
        default=0.5, ge=0, description="Plant size per EV of the fleet, kWp (the plant scales with the fleet)."
    )
    plant_kwp: float | None = Field(default=None, ge=0, description="Absolute plant size; overrides kwp_per_ev.")
    tilt_deg: float = Field(default=20.0, ge=0, le=90)
    azimuth_deg: float = Field(default=180.0, ge=0, lt=360)
    performance_ratio: float = Field(default=0.85, gt=0, le=1)
    transitions: tuple[tuple[float, float, float], ...] = Field(
        default_factory=_default_transitions,
        description="Daily weather-class Markov matrix, rows/cols cloudy, partly cloudy, clear.",
    )
    initial_class: int = Field(default=3, ge=1, le=3)
    class_clear_sky_index: tuple[float, float, float] = Field(
        default=(0.30, 0.65, 0.97), description="Mean clear-sky index of cloudy, partly cloudy, clear days."
    )
    class_variability: tuple[float, float, float] = Field(
        default=(0.10, 0.25, 0.03), description="Intraday spread of the clear-sky index per class."
    )
    variability_corr_min: float = Field(default=40.0, gt=0, description="Correlation time of intraday noise.")
    forecast_accuracy: float = Field(
        default=0.8, ge=0, le=1, description="Probability that the day-ahead class I2 is the true class."
    )
    tmy_path: Path | None = Field(default=None, description="EPW file to replay; None = the bundled San Diego TMY3.")

    @field_validator("transitions")
    @classmethod
    def _stochastic(cls, v: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
        if len(v) != 3 or any(len(row) != 3 for row in v):
            raise ValueError("must be a 3×3 matrix")
        for row in v:
            if any(p < 0 for p in row) or abs(sum(row) - 1.0) > 1e-6:
                raise ValueError("every row must be non-negative and sum to 1")
        return v

    @field_validator("class_clear_sky_index", "class_variability")
    @classmethod
    def _non_negative(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if any(x < 0 for x in v):
            raise ValueError("values must be non-negative")
        return v

    def plant_size_kwp(self, n_evs: int) -> float:
        return self.plant_kwp if self.plant_kwp is not None else self.kwp_per_ev * n_evs


class DriversConfig(_Model):
    """The driver model and how control uses it (docs/design.md §9.7)."""

    quantile: float = Field(default=0.1, gt=0, lt=1, description="Dispatch plans with this quantile of a stay's "
                            "predicted length given it lasted until now (never later than declared): the "
                            "critical set and the laxities.")
    priority_quantile: float | None = Field(default=None, gt=0, lt=1, description="The quantile the priority "
                                            "order ranks the EVs that are not critical by; None: `quantile`.")
    max_iter: int = Field(default=100, ge=1, le=10_000, description="Boosting iterations per quantile.")
    learning_rate: float = Field(default=0.1, gt=0, le=1)
    max_depth: int = Field(default=4, ge=1, le=32)
    min_samples_leaf: int = Field(default=20, ge=1)
    folds: int = Field(default=4, ge=2, le=52, description="Training on a replay: its days' stays are predicted "
                       "by models fitted without them (this many blocks of days), as a site's would be.")


class Config(_Model):
    """Everything a run depends on. `seed` drives every random stream (fleet, days, weather)."""

    seed: int = Field(default=0, ge=0)
    case: Case = Case.load
    time: TimeConfig = Field(default_factory=TimeConfig)
    fleet: FleetConfig = Field(default_factory=FleetConfig)
    commute: CommuteConfig = Field(default_factory=CommuteConfig)
    load: LoadCaseConfig = Field(default_factory=LoadCaseConfig)
    ramp: RampCaseConfig = Field(default_factory=RampCaseConfig)
    pv: PVConfig = Field(default_factory=PVConfig)
    site: SiteConfig = Field(default_factory=SiteConfig)
    drivers: DriversConfig = Field(default_factory=DriversConfig)
    openadr: OpenADRConfig = Field(default_factory=OpenADRConfig,
                                   description="`evfleet openadr-ven`'s settings (docs/openadr.md).")

    @model_serializer(mode="wrap")
    def _without_default_sections(self, handler: SerializerFunctionWrapHandler) -> object:
        # A configuration without a VEN or driver-model settings dumps as it did before the sections existed
        # (the same summary.json).
        data = handler(self)
        if isinstance(data, dict):
            if self.openadr == OpenADRConfig():
                data.pop("openadr", None)
            if self.drivers == DriversConfig():
                data.pop("drivers", None)
        return data

    def clock_skew_s(self) -> float:
        """The tolerated clock skew of a message's stamp (`site.clock_skew_s`, default two control steps)."""
        skew = self.site.clock_skew_s
        return skew if skew is not None else 2.0 * self.time.control_step_min * 60.0

    def with_overrides(self, **values: object) -> Config:
        """A copy with top-level fields replaced, validated like a file would be."""
        data = self.model_dump(mode="json")
        data.update({k: v for k, v in values.items() if v is not None})
        return parse_config(data)

    def with_fleet_size(self, n_evs: int) -> Config:
        data = self.model_dump(mode="json")
        data["fleet"]["n_evs"] = n_evs
        return parse_config(data)

    def digest(self) -> str:
        """A short stable hash of the effective configuration (for models and results).

        Sections added later leave it unchanged while at their defaults, so configurations (and the
        models trained on them) keep the digest they had; `openadr` (the VEN's) is never in it.
        """
        data = self.model_dump(mode="json")
        data.pop("openadr", None)  # the VEN's settings: nothing a model or a run's physics depends on
        if self.site == SiteConfig():
            del data["site"]
        if not self.fleet.chargers:
            del data["fleet"]["chargers"]
        for key in _FLEET_SOURCE_KEYS:  # the sessions source's keys, while at their defaults
            if data["fleet"][key] == _FLEET_SOURCE_DEFAULTS[key]:
                del data["fleet"][key]
        if self.fleet.source != "sessions" or self.fleet.sessions_profile == "stay":  # the curve before the key
            del data["fleet"]["sessions_profile"]
        for key in ("declared_error_mean_h", "declared_error_sd_h"):
            if data["commute"][key] == 0.0:
                del data["commute"][key]
        text = json.dumps(data, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


_FLEET_SOURCE_KEYS = ("source", "sessions_file", "sessions_start", "station_power_kw", "sessions_default_kwh",
                      "sessions_reference", "sessions_history_days")
_FLEET_SOURCE_DEFAULTS = {k: v for k, v in FleetConfig().model_dump(mode="json").items() if k in _FLEET_SOURCE_KEYS}


def _one_line(exc: ValidationError) -> str:
    where, msg = first_error(exc)
    where = where or "config"
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return f"{where}: {msg}{more}"


def parse_config(data: dict) -> Config:
    """Validate a mapping into a Config; raise ConfigError naming the first bad field."""
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_one_line(exc)) from None


def load_config(path: Path | str | None) -> Config:
    """Read a TOML or JSON config file (None: the defaults)."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror or exc}") from None
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            data = tomllib.loads(text)
        elif suffix == ".json":
            data = json.loads(text)
        else:
            raise ConfigError(f"config file {path} must end in .toml or .json")
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: invalid JSON: {exc.msg} at line {exc.lineno}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a table/object")
    try:
        return parse_config(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
