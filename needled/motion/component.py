"""Motion as a daemon component: built once the kinematics step model is loaded."""

from __future__ import annotations

from typing import Any

from needled.events import EventBus
from needled.kinematics.service import Kinematics
from needled.motion.controller import MotionController
from needled.motion.settings import MotionConfig
from needled.motion.stack import MotionStack
from needled.supervisor import Supervisor


class MotionComponent:
    name = "motion"

    def __init__(
        self,
        cfg: MotionConfig,
        kinematics: Kinematics,
        bus: EventBus,
        supervisor: Supervisor,
    ) -> None:
        self._cfg = cfg
        self._kinematics = kinematics
        self._bus = bus
        self._supervisor = supervisor
        self.stack: MotionStack | None = None

    async def start(self) -> None:
        steps = self._kinematics.steps
        if steps is None:
            raise RuntimeError("motion needs the kinematics component started first")
        self.stack = MotionStack(self._cfg, steps, self._bus)
        await self.stack.start()
        # The link's background tasks raise through supervise(): a crash latches FAULT.
        self._supervisor.spawn("motion.link", self.stack.supervise())

    async def stop(self) -> None:
        if self.stack is not None:
            await self.stack.stop()

    @property
    def controller(self) -> MotionController | None:
        return self.stack.controller if self.stack is not None else None

    @property
    def connected(self) -> bool:
        return self.stack is not None and self.stack.link.connected.is_set()

    def health(self) -> dict[str, Any]:
        if self.stack is None:
            return {"ok": False, "detail": "not started"}
        st = self.stack.controller.status()
        detail = "connected" if st.connected else "MCU not connected"
        if st.fault:
            detail = f"fault: {st.fault}"
        return {
            "ok": st.connected and st.fault is None,
            "detail": detail,
            "calibrated": st.calibrated,
            "moving": st.moving,
            "reported_steps": st.reported_steps,
        }
