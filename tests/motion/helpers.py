"""Shared fixtures-by-function for the motion tests (no pytest magic, explicit wiring)."""

from __future__ import annotations

import numpy as np

from needled.kinematics.steps import ChannelSpec, StepModel
from needled.motion.link import McuLink
from needled.motion.settings import MotionConfig
from needled.sim.mcu import SimMcu
from needled.sim.motors import SimMotors
from needled.sim.settings import SimMotorsConfig

FAST = MotionConfig(
    ack_timeout_ms=20.0,
    max_step_rate_hz=30.0,
    default_step_rate_hz=30.0,
    reconnect_backoff_min_ms=20.0,
    reconnect_backoff_max_ms=200.0,
    state_timeout_ms=150.0,
    move_timeout_margin_ms=500.0,
)


def step_model() -> StepModel:
    """The SPEC's four channels, built directly (no URDF needed)."""
    specs = [
        ChannelSpec(0, "Joint_0", ("rotation",), 2.68 / 340, 0, 1, -170, 170, -1.34, 1.34),
        ChannelSpec(1, "Joint_1_1", ("top_a", "top_b"), 0.625e-3, 0, 1, -56, 56, -0.035, 0.035),
        ChannelSpec(
            2, "Joint_1_2", ("bottom_a", "bottom_b"), 0.625e-3, 0, 1, -56, 56, -0.035, 0.035
        ),
        ChannelSpec(3, "Joint_3_1", ("middle",), 0.625e-3, 0, 1, -50, 50, -0.03125, 0.03125),
    ]
    return StepModel({s.channel: s for s in specs})


def sim_mcu(seed: int = 1, **motor_overrides: object) -> SimMcu:
    # Ideal racks (teeth on the zero, no random loss) unless a test asks for the errors.
    ideal: dict[str, object] = {"grid_offset_max_steps": 0.0, "lost_step_probability_any_rate": 0.0}
    cfg = SimMotorsConfig(**{**ideal, **motor_overrides})  # type: ignore[arg-type]
    rng = np.random.default_rng(seed)
    return SimMcu(cfg, rng, SimMotors.from_step_model(cfg, rng, step_model(), {"Joint_0"}))


def memory_link(mcu: SimMcu, config: MotionConfig = FAST, **kw: object) -> McuLink:
    async def opener():  # type: ignore[no-untyped-def]
        return mcu.open_in_memory()

    return McuLink(config, opener=opener, **kw)  # type: ignore[arg-type]
