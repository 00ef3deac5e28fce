"""Vision as a daemon component: the configured camera and the tracking thread."""

from __future__ import annotations

import asyncio
from typing import Any

from needled.events import EventBus
from needled.kinematics.service import Kinematics
from needled.supervisor import Supervisor
from needled.vision.baseplane import DepthView
from needled.vision.camera import build_camera
from needled.vision.markers import MarkerModel
from needled.vision.pipeline import VisionPipeline
from needled.vision.settings import VisionConfig


class VisionComponent:
    name = "vision"

    def __init__(
        self,
        cfg: VisionConfig,
        kinematics: Kinematics,
        bus: EventBus,
        supervisor: Supervisor,
    ) -> None:
        self._cfg = cfg
        self._kinematics = kinematics
        self._bus = bus
        self._supervisor = supervisor
        self.pipeline: VisionPipeline | None = None

    async def start(self) -> None:
        model = self._kinematics.model
        if model is None:
            raise RuntimeError("vision needs the kinematics component started first")
        markers = MarkerModel.from_robot_model(model)
        camera = build_camera(self._cfg)
        self.pipeline = VisionPipeline(self._cfg, camera, markers, self._bus)
        await self.pipeline.start()
        self._supervisor.spawn("vision.thread", self._watch())

    async def _watch(self) -> None:
        """Turn a dead vision thread into a supervised failure (FAULT with its reason)."""
        while True:
            if self.pipeline is not None and self.pipeline.error is not None:
                raise RuntimeError(f"vision thread died: {self.pipeline.error}")
            await asyncio.sleep(0.1)

    async def depth_views(self, n: int, timeout_s: float) -> list[DepthView]:
        """The next ``n`` depth images (:meth:`VisionPipeline.depth_views`)."""
        if self.pipeline is None:
            raise RuntimeError("vision is not started")
        return await self.pipeline.depth_views(n, timeout_s)

    async def stop(self) -> None:
        if self.pipeline is not None:
            await self.pipeline.stop()

    def health(self) -> dict[str, Any]:
        if self.pipeline is None:
            return {"ok": False, "detail": "not started"}
        s = self.pipeline.status
        if s is None:
            return {"ok": self.pipeline.error is None, "detail": "starting"}
        return {
            "ok": s.camera != "error",
            "detail": f"{s.camera}: {s.detail}",
            "fps_hz": round(s.fps_hz, 1),
            "latency_ms": round(s.latency_ms, 1),
            "processing_ms": round(s.processing_ms, 2),
            "dropped_frames": s.dropped_frames,
            "tracker": s.tracker,
        }
