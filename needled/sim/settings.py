"""Configuration section ``[sim]``: the simulated robot world."""

from __future__ import annotations

from pydantic import Field

from needled.motion.settings import SimMotorsConfig
from needled.settings_base import Section
from needled.sim.needle import SimNeedleConfig
from needled.vision.settings import SimCameraConfig


class SimConfig(Section):
    """Simulation is the default runtime; ``enabled = false`` needs real hardware configured."""

    enabled: bool = True
    seed: int = Field(default=1, ge=0, le=2**32 - 1)
    motors: SimMotorsConfig = SimMotorsConfig()
    camera: SimCameraConfig = SimCameraConfig()
    needle: SimNeedleConfig = SimNeedleConfig()
