"""The stack the daemon builds: sim MCU on a pty → link → controller, from config models."""

from __future__ import annotations

import asyncio

import pytest

from needled.motion.settings import MotionConfig, SimMotorsConfig
from needled.motion.stack import MotionStack

from .helpers import step_model


@pytest.mark.asyncio
async def test_stack_moves_the_simulated_robot_through_the_pty() -> None:
    stack = MotionStack(MotionConfig(), SimMotorsConfig(), 11, step_model())
    await stack.start()
    try:
        await stack.link.wait_connected(3)
        await asyncio.sleep(0.2)
        assert stack.truth is not None and stack.sim_mcu is not None
        assert stack.sim_mcu.port_path and stack.sim_mcu.port_path.startswith("/dev/")
        before = stack.truth.true_steps(0)
        res = await stack.controller.move_steps({0: 3})
        assert res.reported_steps == {0: 3}
        assert stack.truth.true_steps(0) == (before[0] + 3,)
        status = stack.controller.status()
        assert status.connected and not status.calibrated and status.position_lost
    finally:
        await stack.stop()
