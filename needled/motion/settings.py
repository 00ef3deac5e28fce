"""Configuration section `[motion]` (placeholder until its component lands)."""

from __future__ import annotations

from needled.settings_base import Section


class MotionConfig(Section):
    """Settings of the motion component."""


class SimMotorsConfig(Section):
    """The simulated motors' and MCU's error model (``[sim.motors]``)."""
