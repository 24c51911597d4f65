"""The `evfleet` commands that run the services on the bus; registered onto the main app."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add the service commands to `app`."""
