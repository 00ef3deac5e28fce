"""Base class for every configuration section.

Config fails closed: unknown keys are errors (``extra="forbid"``), NaN and infinities are
refused in every number (a bound like ``ge=0`` lets +inf through, and no setting means it),
so is true or false for a number (pydantic reads them as 1 and 0: ``move_rate_hz = true``
was a rate of 1 step a second), and models are frozen so a component cannot mutate the
configuration it was given.
"""

from __future__ import annotations

from typing import Any, get_args

from pydantic import BaseModel, ConfigDict, ValidationInfo, field_validator


def _holds_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return True
    if isinstance(value, list | tuple):
        return any(_holds_bool(v) for v in value)
    if isinstance(value, dict):
        return any(_holds_bool(v) for v in value.values())
    return False


def _admits_bool(annotation: Any) -> bool:
    """Whether a type (unions, containers and Annotated included) has a bool in it; a model
    within it answers for its own fields."""
    if annotation is bool or annotation is Any:
        return True
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return True
    return any(_admits_bool(a) for a in get_args(annotation))


class NumbersNotBools(BaseModel):
    """A model whose fields refuse a bool anywhere in a value whose type has no bool in it
    (JSON's and TOML's true and false are no numbers): the config sections and the REST
    request bodies."""

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_for_a_number(cls, value: Any, info: ValidationInfo) -> Any:
        name = info.field_name
        field = cls.model_fields.get(name) if name is not None else None
        if field is not None and _holds_bool(value) and not _admits_bool(field.annotation):
            raise ValueError("a number, not true or false")
        return value


class Section(NumbersNotBools):
    """A strict, immutable configuration section."""

    model_config = ConfigDict(
        extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False
    )
