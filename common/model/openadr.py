"""The `[openadr]` section of the common configuration: what `evfleet openadr-ven` does with a VTN's events.

Every key has a default, so a config file says only what differs; at its defaults the section is left
out of the configuration's dump, and it is never part of its digest (`Config.digest`): a VEN's settings
change nothing a model was trained on. The certificate files are checked where they are used (the
VEN's start, `OpenADRSecurity.unreadable`), not when the file is read: every service reads the same
configuration, most of them on hosts without the VEN's key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

FINGERPRINT = r"^([0-9A-F]{2}:){9}[0-9A-F]{2}$"  # OpenADR's: the last 10 bytes of the certificate's SHA-256
SIMPLE_LEVELS = (0, 1, 2, 3)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class OpenADRSecurity(_Model):
    """OpenADR 2.0b's: TLS with a client certificate, XML signatures, the VTN's certificate fingerprint.

    Production needs all three (`cert`, `key`, `vtn_fingerprint`, an `https://` VTN URL); a lab may run
    plain HTTP without signing (nothing set). The certificate and key serve both TLS and signing."""

    cert: Path | None = Field(default=None, description="The VEN's certificate (PEM): TLS client and signing.")
    key: Path | None = Field(default=None, description="Its private key (PEM).")
    passphrase_file: Path | None = Field(default=None, description="The key's passphrase, first line of this file.")
    ca_file: Path | None = Field(default=None, description="The CA(s) the VTN's TLS certificate is checked against.")
    vtn_fingerprint: str | None = Field(default=None, pattern=FINGERPRINT,
                                        description="The VTN's certificate fingerprint: a message signed by any "
                                                    "other is refused (counted `fingerprint`).")
    sign: bool = Field(default=True, description="Sign what the VEN sends (with cert and key).")
    check_hostname: bool = Field(default=True, description="Check the VTN's name against its TLS certificate.")

    @model_validator(mode="after")
    def _pairs(self) -> OpenADRSecurity:
        if (self.cert is None) != (self.key is None):
            raise ValueError("cert and key go together")
        if self.cert is not None and self.ca_file is None:
            raise ValueError("cert needs ca_file (the CA the VTN's TLS certificate is checked against)")
        return self

    def unreadable(self) -> str | None:
        """The first file named here that cannot be read, as `name: path: why`; None when all can."""
        for name in ("cert", "key", "passphrase_file", "ca_file"):
            path = getattr(self, name)
            if path is None:
                continue
            try:
                with Path(path).open("rb") as f:
                    f.read(1)
            except OSError as exc:
                return f"{name}: {path}: {exc.strerror or exc}"
        return None

    def passphrase(self) -> str | None:
        if self.passphrase_file is None:
            return None
        return Path(self.passphrase_file).read_text(encoding="utf-8").splitlines()[0]


def _default_simple_levels() -> dict[int, float]:
    return {0: 1.0, 1: 0.5, 2: 0.25, 3: 0.0}


class OpenADRConfig(_Model):
    """What the VEN does with the VTN's events, and what it tells it (docs/openadr.md)."""

    ven_id: str | None = Field(default=None, max_length=256, description="Our venID, if the utility assigned "
                               "one out of band; default: the one the VTN gives at registration.")
    base_curve: Path | None = Field(default=None, description="The curve without any event (CSV or JSON as "
                                    "`reference-feed --file`): published as the site's purchase, events on top; "
                                    "what a cancelled event's intervals return to. None: 0 kW outside events.")
    simple_levels: dict[int, float] = Field(default_factory=_default_simple_levels,
                                            description="SIMPLE level → multiplier of the base curve; a level "
                                            "not listed is an opt-out ({}: opt out of every SIMPLE event).")
    opt: Literal["auto", "always", "never"] = Field(default="auto", description="auto: the opt rule "
                                                    "(docs/openadr.md); always / never: in / out of every event.")
    capacity_kw: float | None = Field(default=None, gt=0, le=1e9, description="The most the site draws; default: "
                                      "site.max_kw, or every EV of the fleet at its station's maximum.")
    expected_daily_kwh: float | None = Field(default=None, gt=0, le=1e9, description="What the site's EVs take in "
                                             "a day; default: the fleet model's E (docs/design.md §5.2).")
    energy_margin: float = Field(default=0.1, ge=0, le=10, description="An event may ask this much more energy.")
    default_unit: Literal["kW", "W"] | None = Field(default="kW", description="A power signal without an itemBase "
                                                    "is in this unit (None: refused as invalid data).")
    max_clock_skew_s: float = Field(default=30.0, gt=0, le=86_400, description="Beyond this, the VTN's clock "
                                    "(its HTTP Date) is taken to differ from ours: event times are moved onto "
                                    "ours by the offset, flagged.")
    vtn_timeout_s: float | None = Field(default=None, gt=0, le=86_400, description="No answer from the VTN for "
                                        "this long: flagged unreachable (default: three polls, at least 10 s).")
    retry_s: float = Field(default=2.0, gt=0, le=3600, description="First wait before registering again.")
    retry_max_s: float = Field(default=60.0, gt=0, le=86_400, description="The longest wait between attempts.")
    report_min_s: float = Field(default=1.0, gt=0, le=86_400, description="The shortest report interval offered.")
    report_max_s: float = Field(default=3600.0, gt=0, le=86_400, description="The longest report interval offered.")
    security: OpenADRSecurity = Field(default_factory=OpenADRSecurity)

    @model_validator(mode="after")
    def _order(self) -> OpenADRConfig:
        if self.report_min_s > self.report_max_s:
            raise ValueError("report_min_s must not exceed report_max_s")
        if any(not 0 <= v <= 10 for v in self.simple_levels.values()) or any(
                k not in SIMPLE_LEVELS for k in self.simple_levels):
            raise ValueError("simple_levels: levels 0–3, multipliers 0 … 10")
        return self
