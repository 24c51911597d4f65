"""A validation error reads as one line in our words: where, and what — never pydantic's "Value error, " prefix."""

from __future__ import annotations

import pytest
from pydantic import BaseModel, Field, ValidationError, field_validator, model_validator

from common.model.validation import first_error
from services.cli.helpers import UserError, validated


class Options(BaseModel):
    days: int = Field(ge=1)
    name: str = "a"

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        if not v.isalpha():
            raise ValueError(f"{v!r}: letters only")
        return v

    @model_validator(mode="after")
    def _both(self) -> Options:
        if self.days == 7 and self.name == "week":
            raise ValueError("a week is 7 days already: give one of them")
        return self


def _error(**values: object) -> ValidationError:
    with pytest.raises(ValidationError) as exc:
        Options(**values)
    return exc.value


def test_the_first_error_in_our_words() -> None:
    assert first_error(_error(days=0)) == ("days", "Input should be greater than or equal to 1")
    assert first_error(_error(days=1, name="a1")) == ("name", "'a1': letters only")
    assert first_error(_error(days=7, name="week")) == ("", "a week is 7 days already: give one of them")


def test_a_cli_option_error_names_the_option_without_the_prefix() -> None:
    for values, line in (({"days": 1, "name": "a1"}, "--name: 'a1': letters only"),
                         ({"days": 7, "name": "week"}, "a week is 7 days already: give one of them")):
        with pytest.raises(UserError) as exc:
            validated(Options, **values)
        assert str(exc.value) == line
