"""The daemon's own link and controller against the AVR firmware in simavr."""

from __future__ import annotations

import asyncio

import pytest

from needled.kinematics.steps import ChannelSpec, StepModel
from needled.motion.controller import MotionController, MotionError
from needled.motion.link import McuLink
from needled.motion.settings import MotionConfig
from needled.sim.targets import ProcessTarget, build_firmware

pytestmark = pytest.mark.firmware


def step_model() -> StepModel:
    specs = [
        ChannelSpec(0, "Joint_0", ("rotation",), 2.68 / 340, 0, 1, -170, 170, -1.34, 1.34),
        ChannelSpec(1, "Joint_1_1", ("top_a", "top_b"), 0.625e-3, 0, 1, -56, 56, -0.035, 0.035),
        ChannelSpec(
            2, "Joint_1_2", ("bottom_a", "bottom_b"), 0.625e-3, 0, 1, -56, 56, -0.035, 0.035
        ),
        ChannelSpec(3, "Joint_3_1", ("middle",), 0.625e-3, 0, 1, -50, 50, -0.03125, 0.03125),
    ]
    return StepModel({s.channel: s for s in specs})


@pytest.mark.asyncio
async def test_controller_on_simavr_firmware() -> None:
    why = build_firmware("simavr")
    if why is not None:
        pytest.skip(f"simavr firmware unavailable: {why}")
    target = ProcessTarget("simavr")
    await target.start()
    cfg = MotionConfig(max_step_rate_hz=30.0, default_step_rate_hz=30.0)
    link = McuLink(cfg, url=target.port_path)
    ctl = MotionController(cfg, link, step_model())
    events: list[str] = []
    link.listeners.append(lambda e: events.append(e.kind))
    await link.start()
    await ctl.start()
    try:
        await link.wait_connected(5)
        await asyncio.sleep(0.3)  # limits pushed
        await ctl.declare_position({0: 0, 1: 0, 2: 0, 3: 0})
        res = await ctl.move_to_joints(
            {"Joint_0": 5 * 2.68 / 340, "Joint_1_1": 0.00125, "Joint_1_2": 0.0, "Joint_3_1": 0.0}
        )
        assert res.reported_steps == {0: 5, 1: 2, 2: 0, 3: 0}
        move = asyncio.create_task(ctl.move_steps({3: 40}, rate_hz=8.0))
        await asyncio.sleep(0.4)
        target.reset()  # brown-out mid-move
        with pytest.raises(MotionError):
            await move
        assert "mcu_reset" in events and ctl.position_lost and not ctl.calibrated
        await link.wait_connected(5)  # a new session after the reset
        assert link.session == 2
    finally:
        await ctl.stop()
        await link.stop()
        await target.stop()
