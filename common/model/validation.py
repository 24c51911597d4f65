"""A pydantic validation error as what a person reads: where, and what is wrong — in one line."""

from __future__ import annotations

from pydantic import ValidationError

# pydantic prefixes what a validator raised: "Value error, give one of policy or model". The text after it is ours.
_PREFIXES = ("Value error, ", "Assertion failed, ")


def first_error(exc: ValidationError) -> tuple[str, str]:
    """(where, message) of the first error: the field's dotted location ("" for the model itself) and pydantic's
    message without the prefix it adds to a validator's own words."""
    e = exc.errors(include_url=False, include_input=False)[0]
    msg = str(e["msg"])
    for prefix in _PREFIXES:
        msg = msg.removeprefix(prefix)
    return ".".join(str(p) for p in e["loc"]), msg
