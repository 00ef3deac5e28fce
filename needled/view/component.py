"""The 3D view as a daemon component: built once the kinematics model is loaded."""

from __future__ import annotations

from typing import Any

from needled.kinematics.service import Kinematics
from needled.view.scene import RequestHandler, RobotScene


class ViewComponent:
    name = "view"

    def __init__(
        self, kinematics: Kinematics, host: str, port: int, on_request: RequestHandler
    ) -> None:
        self._kinematics = kinematics
        self.host, self.port = host, port
        self._on_request = on_request
        self.scene: RobotScene | None = None

    async def start(self) -> None:
        model = self._kinematics.model
        if model is None:
            raise RuntimeError("the 3D view needs the kinematics component started first")
        self.scene = RobotScene(self._kinematics.cfg, model, self.host, self.port, self._on_request)
        await self.scene.start()

    async def stop(self) -> None:
        if self.scene is not None:
            await self.scene.stop()
            self.scene = None

    def health(self) -> dict[str, Any]:
        up = self.scene is not None and self.scene.running
        return {"ok": up, "detail": f"http://{self.host}:{self.port}" if up else "down"}
