"""Base class for every configuration section.

Config fails closed: unknown keys are errors (``extra="forbid"``), NaN and infinities are
refused in every number (a bound like ``ge=0`` lets +inf through, and no setting means it),
and models are frozen so a component cannot mutate the configuration it was given.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Section(BaseModel):
    """A strict, immutable configuration section."""

    model_config = ConfigDict(
        extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False
    )
