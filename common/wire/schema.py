"""The JSON Schema export of the wire contract: one schema per message type (`evfleet schema --out DIR`)."""

from __future__ import annotations

import json
from pathlib import Path

from common.wire.columns import ChargeCommandColumns, EVStatusColumns
from common.wire.messages import (
    SCHEMA_VERSION,
    ChargeCommand,
    ChargeCommandBatch,
    EVStatus,
    EVStatusBatch,
    Message,
    PVSample,
    ReferenceSchedule,
    Telemetry,
    Tick,
)

MESSAGE_TYPES: tuple[type[Message], ...] = (
    EVStatus, PVSample, ChargeCommand, Tick, Telemetry, EVStatusBatch, ChargeCommandBatch, EVStatusColumns,
    ChargeCommandColumns, ReferenceSchedule,
)


def json_schemas() -> dict[str, dict]:
    """The JSON Schema of every message, by kind.

    `v` is required (`const` 1, no default), as `decode` requires it: the Python models default it
    so that code never passes it, but a message on the wire without it is refused (`version`).
    Messages nested in a batch (`$defs`) keep it optional, as the decoder accepts them without it.
    """
    out = {}
    for model in MESSAGE_TYPES:
        schema = model.model_json_schema(mode="validation")
        schema["properties"]["v"].pop("default", None)
        schema["required"] = ["v", *(f for f in schema.get("required", []) if f != "v")]
        schema["$id"] = f"https://evfleet.dev/schema/v{SCHEMA_VERSION}/{model.kind}.json"
        schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
        schema["x-encoding"] = "msgpack map of the properties"
        out[model.kind] = schema
    return out


def write_schemas(out_dir: Path) -> list[Path]:
    """Write `<kind>.schema.json` for every message into `out_dir`; return the paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for kind, schema in json_schemas().items():
        path = out_dir / f"{kind}.schema.json"
        path.write_text(json.dumps(schema, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        paths.append(path)
    return paths
