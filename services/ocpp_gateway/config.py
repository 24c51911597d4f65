"""The gateway's configuration file (`evfleet ocpp-gateway --config F`, TOML or JSON): pydantic at the boundary.

Everything has a default, so a file only says what differs; an unknown key or a bad value exits 2 with
one line naming it. The defaults a station without ISO 15118 needs is told live here (docs/ocpp.md):
per id token first, then per station, then the gateway's `defaults`.
"""

from __future__ import annotations

import hashlib
import hmac
import re
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from common.model.config import DEFAULT_TIMEZONE
from common.model.driver_ids import token_key
from common.wire.messages import Id
from services.files import read_table, validation_line

# OCPP 2.0.1's identityString (the last URL segment; 1.6's chargeBoxIdentity) is at most 48 characters; it also
# becomes a zenoh key chunk (`alive/station/<id>`), so the key alphabet applies too.
STATION_PATTERN = r"^[A-Za-z0-9_.:@+=-]{1,48}$"
StationId = Annotated[str, Field(pattern=STATION_PATTERN)]
HHMM = re.compile(r"^([01]\d|2[0-3]):[0-5]\d$")


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Assumptions(_Model):
    """What a driver did not declare (no NotifyEVChargingNeeds): the values the gateway reports instead.

    Every value used from here is counted as assumed (`assumed` in the gateway's counters and log)."""

    departure: str | None = Field(default=None, description="HH:MM on the site's wall clock: the next such time "
                                  "after plug-in (null: not declared; the aggregator's default stay applies).")
    stay_h: float | None = Field(default=None, gt=0, le=168, description="Or: a stay of this many hours from plug-in.")
    energy_kwh: float | None = Field(default=None, ge=0, le=1e4, description="Energy the driver wants this stay.")
    battery_kwh: float | None = Field(default=None, gt=0, le=1e4, description="Battery capacity: with the SoC the "
                                      "station meters, the energy to full (null without it).")

    @field_validator("departure")
    @classmethod
    def _hhmm(cls, v: str | None) -> str | None:
        if v is not None and not HHMM.match(v):
            raise ValueError(f"{v!r} is not HH:MM")
        return v

    @model_validator(mode="after")
    def _one(self) -> Assumptions:
        if self.departure is not None and self.stay_h is not None:
            raise ValueError("give departure or stay_h, not both")
        return self


class IdTokenEntry(Assumptions):
    """A driver's card or contract (the `idToken` of TransactionEvent): its EV id and what it usually needs."""

    ev_id: Id | None = Field(default=None, description="The EV id on the bus (default: the token itself).")


class OcppStation(Assumptions):
    """A charging station allowed to connect, and what the gateway must know of it."""

    id: StationId
    rate_unit: Literal["W", "A"] | None = Field(default=None, description="The chargingRateUnit its profiles use "
                                                "(an override). None: W for OCPP 2.0.1; for 1.6 what the station's "
                                                "ChargingScheduleAllowedChargingRateUnit allows (W when both, A when "
                                                "it cannot be read).")
    phases: int = Field(default=3, ge=1, le=3, description="Phases of an AC station (A limits are per phase).")
    voltage_v: float = Field(default=230.0, gt=0, le=1500, description="Phase voltage for A ↔ kW.")
    max_power_kw: float = Field(default=11.0, gt=0, le=1e4, description="The most it delivers (an EV's own "
                                "maximum from its needs is taken when lower).")
    min_power_kw: float = Field(default=0.0, ge=0, le=1e4, description="The least it delivers while charging "
                                "(IEC 61851: 6 A).")
    modulating: bool = Field(default=True, description="It follows a limit between min and max (smart charging); "
                             "false: on/off.")
    fail_safe_kw: float | None = Field(default=None, ge=0, le=1e4, description="The TxDefaultProfile's limit "
                                       "(default: the gateway's; null there: full power).")
    station_limit_kw: float | None = Field(default=None, gt=0, le=1e5, description="OCPP 1.6: the station's own "
                                           "limit over all its connectors, sent as a ChargePointMaxProfile on "
                                           "connector 0 at boot (null: none sent).")


class ClosedLoop(_Model):
    """How the gateway judges a station against the limit it holds (docs/ocpp.md, the closed loop)."""

    enabled: bool = Field(default=True, description="Off: no station is ever flagged.")
    intervals: int = Field(default=2, ge=1, le=100, description="Metering intervals in a row, after the profile "
                           "was accepted, that make a station not_following (or, drawing ≈ 0, not_drawing).")
    tolerance_kw: float = Field(default=0.5, ge=0, le=1e3, description="Drawn beyond the limit by more than "
                                "max(tolerance_kw, tolerance × limit) is not following.")
    tolerance: float = Field(default=0.1, ge=0, le=10, description="… the relative part.")
    idle_kw: float = Field(default=0.2, ge=0, le=1e3, description="At most this is drawing ≈ 0.")
    recheck_s: float = Field(default=3600.0, gt=0, le=7 * 86_400, description="A not_drawing flag from the meter "
                             "is lifted after this long (station time) so the EV is tried again (it gets no power "
                             "meanwhile, so its meter cannot tell).")


class GatewayConfig(_Model):
    """`evfleet ocpp-gateway --config F`: one file for OCPP 2.0.1 and 1.6J stations alike."""

    gateway_id: Id = Field(default="ocpp", description="The gateway's id on the bus: gateway/<id>/status, …/cmd.")
    timezone: str = Field(default=DEFAULT_TIMEZONE, description="The site's IANA zone: `departure` HH:MM defaults "
                          "are on its wall clock.")
    stations: list[OcppStation] = Field(default_factory=list, description="The stations allowed to connect.")
    allow_unknown: bool = Field(default=False, description="Accept station ids not listed (with `station` "
                                "defaults); off: refused with HTTP 404.")
    station: OcppStation = Field(default_factory=lambda: OcppStation(id="default"),
                                  description="What an unlisted station (allow_unknown) is taken to be.")
    id_tokens: dict[str, IdTokenEntry] = Field(default_factory=dict, description="Per idToken value, in any "
                                               "case (OCPP's id tokens are case-insensitive).")
    defaults: Assumptions = Field(default_factory=lambda: Assumptions(energy_kwh=10.0),
                                  description="The last resort for every station (10 kWh: a day's commute).")
    ev_id: Literal["id_token", "evse"] = Field(default="id_token", description="EV id: the transaction's idToken "
                                               "(a listed token's ev_id), or <station>-<evse>; a transaction "
                                               "without a token is always <station>-<evse>.")
    fail_safe_kw: float | None = Field(default=None, ge=0, le=1e4, description="TxDefaultProfile limit sent at "
                                       "boot; null: the station's full power (max_power_kw).")
    heartbeat_s: int = Field(default=300, ge=1, le=86_400, description="The interval told in BootNotification.")
    batch_s: float = Field(default=1.0, gt=0, le=60, description="Live: statuses that changed are published at "
                           "most this often, in one batch.")
    full_batch_s: float = Field(default=60.0, gt=0, le=1200, description="Live: every EV is published at least "
                                "this often (the aggregator wants one per control step).")
    presence_grace_s: float = Field(default=30.0, ge=0, le=3600, description="A station whose WebSocket dropped "
                                    "this long has its EVs reported unplugged.")
    rate_per_s: float = Field(default=20.0, gt=0, le=1e5, description="Messages a station may send per second, "
                              "sustained; beyond: CALLERROR and dropped.")
    burst: int = Field(default=200, ge=1, le=1_000_000, description="… and at once.")
    response_timeout_s: float = Field(default=30.0, gt=0, le=600, description="How long a station may take to "
                                      "answer a SetChargingProfile.")
    meter_interval_s: int = Field(default=60, ge=0, le=3600, description="OCPP 1.6: MeterValueSampleInterval set "
                                  "by ChangeConfiguration at boot (0: left as the station has it).")
    closed_loop: ClosedLoop = Field(default_factory=ClosedLoop, description="Stations that do not do as told.")
    security_profile: Literal[0, 1, 2] = Field(default=0, description="0: none (a lab); 1: HTTP basic auth; "
                                               "2: basic auth over TLS (wss://).")
    credentials: Path | None = Field(default=None, description="Profiles 1–2: the station credentials file of "
                                     "`evfleet secure-profile` (ocpp/<gateway>/credentials.json).")
    tls_cert: Path | None = Field(default=None, description="Profile 2: the gateway's certificate (PEM).")
    tls_key: Path | None = Field(default=None, description="Profile 2: its private key (PEM).")

    @field_validator("timezone")
    @classmethod
    def _zone(cls, v: str) -> str:
        from zoneinfo import ZoneInfo

        try:
            ZoneInfo(v)
        except Exception:
            raise ValueError(f"unknown time zone {v!r}") from None
        return v

    @field_validator("id_tokens")
    @classmethod
    def _fold_tokens(cls, v: dict[str, IdTokenEntry]) -> dict[str, IdTokenEntry]:
        """Keyed as the gateway compares tokens (`token_key`); two keys that differ only in case are one token."""
        out: dict[str, IdTokenEntry] = {}
        first: dict[str, str] = {}
        for token, entry in v.items():
            key = token_key(token)
            if key in first:
                raise ValueError(f"{first[key]!r} and {token!r} are one token (OCPP's id tokens are case-insensitive)")
            first[key], out[key] = token, entry
        return out

    @field_validator("credentials", "tls_cert", "tls_key")
    @classmethod
    def _exists(cls, p: Path | None) -> Path | None:
        if p is not None and not p.is_file():
            raise ValueError(f"no such file {p}")
        return p

    @model_validator(mode="after")
    def _check(self) -> GatewayConfig:
        ids = [s.id for s in self.stations]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"station listed twice: {', '.join(dup)}")
        if self.security_profile >= 1 and self.credentials is None:
            raise ValueError(f"security_profile {self.security_profile} needs `credentials`")
        if self.security_profile == 2 and (self.tls_cert is None or self.tls_key is None):
            raise ValueError("security_profile 2 needs tls_cert and tls_key")
        return self

    def station_entry(self, station_id: str) -> OcppStation | None:
        """The station's entry; an unlisted one is the `station` template when unknown ids are allowed."""
        for s in self.stations:
            if s.id == station_id:
                return s
        return self.station.model_copy(update={"id": station_id}) if self.allow_unknown else None


class StationCredential(_Model):
    """One station's basic-auth password as the gateway keeps it: salted SHA-256 (the passwords are 32 random
    characters, about 190 bits: no dictionary to guard against, so a slow hash would only slow 1,000 stations
    reconnecting at once)."""

    salt: str = Field(pattern=r"^[0-9a-f]{32}$")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")

    @staticmethod
    def make(password: str, salt: str) -> StationCredential:
        return StationCredential(salt=salt, sha256=hashlib.sha256((salt + password).encode()).hexdigest())

    def check(self, password: str) -> bool:
        got = hashlib.sha256((self.salt + password).encode()).hexdigest()
        return hmac.compare_digest(got, self.sha256)


class CredentialsFile(_Model):
    stations: dict[str, StationCredential]


def load_config(path: Path | None) -> GatewayConfig:
    """The validated config (defaults without a file); ValueError with one line otherwise."""
    if path is None:
        return GatewayConfig()
    data = read_table(path)
    try:
        return GatewayConfig.model_validate(data)
    except ValidationError as exc:
        raise ValueError(validation_line(path, exc)) from None


def load_credentials(path: Path) -> CredentialsFile:
    try:
        return CredentialsFile.model_validate(read_table(path))
    except ValidationError as exc:
        raise ValueError(validation_line(path, exc)) from None
