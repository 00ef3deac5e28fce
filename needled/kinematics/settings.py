"""Configuration section `[kinematics]` (placeholder until its component lands)."""

from __future__ import annotations

from needled.settings_base import Section


class KinematicsConfig(Section):
    """Settings of the kinematics component."""
