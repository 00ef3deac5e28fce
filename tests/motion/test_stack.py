"""The stack the daemon builds: link → controller, opened on a port path as a real MCU's,
here a simulated MCU's pseudo-terminal."""

from __future__ import annotations

import asyncio

import pytest

from needled.motion.settings import MotionConfig
from needled.motion.stack import MotionStack

from .helpers import sim_mcu, step_model


@pytest.mark.asyncio
async def test_stack_moves_the_simulated_robot_through_the_pty() -> None:
    mcu = sim_mcu(11)
    await mcu.start()
    assert mcu.port_path and mcu.port_path.startswith("/dev/")
    stack = MotionStack(MotionConfig(port=mcu.port_path), step_model())
    await stack.start()
    try:
        await stack.link.wait_connected(3)
        await asyncio.sleep(0.2)
        before = mcu.motors.true_steps(0)
        res = await stack.controller.move_steps({0: 3})
        assert res.reported_steps == {0: 3}
        assert mcu.motors.true_steps(0) == (before[0] + 3,)
        status = stack.controller.status()
        assert status.connected and not status.calibrated and status.position_lost
    finally:
        await stack.stop()
        await mcu.stop()
