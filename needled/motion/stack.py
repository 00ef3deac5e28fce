"""What the daemon builds for motion from config: sim MCU (when ``port = "sim"``), link,
controller, started and stopped in order.

Usage::

    stack = MotionStack(cfg.motion, cfg.sim.motors, cfg.sim.seed, step_model, bus)
    await stack.start()          # sim MCU pty → link (connects in the background) → controller
    stack.controller.move_to_joints(...)
    stack.truth                  # SimMotors (read-only truth accessor) or None on hardware
    await stack.supervise()      # raises if a background task of the link crashed
    await stack.stop()
"""

from __future__ import annotations

import numpy as np

from needled.events import EventBus
from needled.kinematics.steps import StepModel
from needled.motion.controller import MotionController
from needled.motion.link import McuLink
from needled.motion.settings import MotionConfig, SimMotorsConfig
from needled.motion.sim_mcu import SimMcu
from needled.sim.motors import SimMotors


class MotionStack:
    def __init__(
        self,
        motion: MotionConfig,
        sim_motors: SimMotorsConfig,
        seed: int,
        step_model: StepModel,
        bus: EventBus | None = None,
    ) -> None:
        self.sim_mcu: SimMcu | None = None
        self.truth: SimMotors | None = None
        if motion.port == "sim":
            # Own generators for the motors and the line, so adding line faults does not
            # change where the motors power up.
            seeds = np.random.SeedSequence(seed).spawn(2)
            self.truth = SimMotors.from_step_model(
                sim_motors, np.random.default_rng(seeds[0]), step_model
            )
            self.sim_mcu = SimMcu(sim_motors, np.random.default_rng(seeds[1]), self.truth)
        self.link = McuLink(motion, opener=self._open if self.sim_mcu else None, bus=bus)
        self.controller = MotionController(motion, self.link, step_model, bus)
        self._cfg = motion

    async def _open(self):  # type: ignore[no-untyped-def]
        import serial_asyncio

        assert self.sim_mcu is not None and self.sim_mcu.port_path is not None
        # Through the pty, exactly as a real port would be opened.
        return await serial_asyncio.open_serial_connection(
            url=self.sim_mcu.port_path, baudrate=self._cfg.baud
        )

    async def start(self) -> None:
        if self.sim_mcu is not None:
            await self.sim_mcu.start()
        await self.link.start()
        await self.controller.start()

    async def supervise(self) -> None:
        await self.link.supervise()

    async def stop(self) -> None:
        try:
            await self.controller.stop()
            await self.link.stop()
        finally:
            if self.sim_mcu is not None:
                await self.sim_mcu.stop()
