"""Configuration section `[vision]` (placeholder until its component lands)."""

from __future__ import annotations

from needled.settings_base import Section


class VisionConfig(Section):
    """Settings of the vision component."""


class SimCameraConfig(Section):
    """The simulated D435i's error model (``[sim.camera]``)."""
