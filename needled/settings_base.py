"""Base class for every configuration section.

Config fails closed: unknown keys are errors (``extra="forbid"``) and models are frozen so a
component cannot mutate the configuration it was given.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Section(BaseModel):
    """A strict, immutable configuration section."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)
