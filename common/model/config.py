"""The one configuration model of evfleet.

Every parameter of the design (docs/design.md §2–5) lives here with the paper's value as its
default. Services, the simulator and the CLI all read the same `Config`; a config file
(TOML or JSON) overrides any subset of it.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from datetime import datetime
from enum import Enum, StrEnum
from pathlib import Path
from typing import Literal
from zoneinfo import ZoneInfo

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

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


class TimeConfig(_Model):
    """Simulated time: steps and the calendar it maps to (docs/design.md §2)."""

    epoch: datetime = Field(
        default=datetime(2020, 4, 1, 0, 0, tzinfo=ZoneInfo("America/Los_Angeles")),
        description="Local midnight at which simulated day 0 starts (timezone-aware).",
    )
    timezone: str = Field(default="America/Los_Angeles", description="IANA zone of the site.")
    sim_step_min: int = Field(default=10, gt=0, description="Simulation step δs in minutes.")
    control_step_min: int = Field(default=20, gt=0, description="Control step δc in minutes.")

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


class FleetConfig(_Model):
    """The EVs (docs/design.md §3): size, battery and charger."""

    n_evs: int = Field(default=100, gt=0, le=1_000_000)
    battery_kwh: float = Field(default=16.67, gt=0)
    charge_power_kw: float = Field(default=5.0, gt=0, description="On/off charging power.")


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


class WeatherClass(int, Enum):
    cloudy = 1
    partly_cloudy = 2
    clear = 3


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
        """A short stable hash of the effective configuration (for models and results)."""
        text = json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _one_line(exc: ValidationError) -> str:
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"]) or "config"
    msg = err["msg"].removeprefix("Value error, ")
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
