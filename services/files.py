"""Reading the services' own TOML / JSON files (an OCPP gateway's stations, a mesh's sites): one line per error."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

from pydantic import ValidationError

from common.model.validation import first_error


def read_table(path: Path) -> object:
    """The parsed file: TOML when it ends in .toml, JSON otherwise; ValueError with one line naming it."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        return tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        kind = "TOML" if path.suffix.lower() == ".toml" else "JSON"
        raise ValueError(f"{path}: not valid {kind}: {str(exc).splitlines()[0]}") from None


def validation_line(path: Path, exc: ValidationError) -> str:
    """A model's first validation error as one line: the file, where in it, what is wrong."""
    where, msg = first_error(exc)
    return f"{path}: {where + ': ' if where else ''}{msg}"
