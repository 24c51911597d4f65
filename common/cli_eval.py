"""The `evfleet evaluate` and `evfleet reproduce` commands; registered onto the main app."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add the evaluation commands to `app`."""
