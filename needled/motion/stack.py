"""What the daemon builds for motion from config: the MCU link and the controller, started
and stopped in order.

Usage::

    stack = MotionStack(cfg.motion, step_model, bus)
    await stack.start()          # link (connects in the background) → controller
    stack.controller.move_to_joints(...)
    await stack.supervise()      # raises if a background task of the link crashed
    await stack.stop()

The MCU is whatever ``cfg.motion.port`` names: the cart's Arduino, or the simulator's
pseudo-terminal (the daemon points ``port`` there in simulation). Nothing here knows which.
"""

from __future__ import annotations

from needled.events import EventBus
from needled.kinematics.steps import StepModel
from needled.motion.controller import MotionController
from needled.motion.link import McuLink, Opener
from needled.motion.settings import MotionConfig


class MotionStack:
    def __init__(
        self,
        motion: MotionConfig,
        step_model: StepModel,
        bus: EventBus | None = None,
        opener: Opener | None = None,
    ) -> None:
        self.link = McuLink(motion, opener=opener, bus=bus)
        self.controller = MotionController(motion, self.link, step_model, bus)

    async def start(self) -> None:
        await self.link.start()
        await self.controller.start()

    async def supervise(self) -> None:
        await self.link.supervise()

    async def stop(self) -> None:
        try:
            await self.controller.stop()
        finally:
            await self.link.stop()
