"""Vision as a daemon component: camera + tracking thread, fed (in simulation) by the
simulated robot's true joints."""

from __future__ import annotations

import asyncio
from collections.abc import Mapping
from typing import Any

from needled.events import EventBus
from needled.kinematics.service import Kinematics
from needled.motion.component import MotionComponent
from needled.supervisor import Supervisor
from needled.vision.camera import build_camera
from needled.vision.markers import MarkerModel
from needled.vision.pipeline import VisionPipeline
from needled.vision.settings import SimCameraConfig, VisionConfig

# How often the simulated camera's view of the true joints is refreshed (s): well above the
# 30 fps frame rate, so motion blur samples a smooth trajectory.
TRUTH_PERIOD_S = 0.004


class VisionComponent:
    name = "vision"

    def __init__(
        self,
        cfg: VisionConfig,
        sim_camera: SimCameraConfig | None,
        seed: int,
        kinematics: Kinematics,
        motion: MotionComponent,
        bus: EventBus,
        supervisor: Supervisor,
    ) -> None:
        self._cfg = cfg
        self._sim_camera = sim_camera
        self._seed = seed
        self._kinematics = kinematics
        self._motion = motion
        self._bus = bus
        self._supervisor = supervisor
        self.pipeline: VisionPipeline | None = None
        # The vision thread reads this reference; the loop replaces it whole, never mutates
        # it, so the thread always sees one consistent snapshot.
        self._truth: Mapping[str, float] = {}

    async def start(self) -> None:
        model = self._kinematics.model
        if model is None:
            raise RuntimeError("vision needs the kinematics component started first")
        markers = MarkerModel.from_robot_model(model)
        truth = None
        if self._cfg.camera.type == "sim":
            if self._sim_camera is None or self._motion.stack is None:
                raise RuntimeError('vision camera type "sim" needs the simulated robot')
            if self._motion.stack.truth is None:
                raise RuntimeError('vision camera type "sim" needs motion.port = "sim"')
            self._refresh_truth()
            truth = self._read_truth
            self._supervisor.spawn("vision.truth", self._follow_truth())
        camera = build_camera(
            self._cfg, self._sim_camera or SimCameraConfig(), markers, self._seed, truth
        )
        self.pipeline = VisionPipeline(self._cfg, camera, markers, self._bus)
        await self.pipeline.start()
        self._supervisor.spawn("vision.thread", self._watch())

    def _read_truth(self) -> Mapping[str, float]:
        return self._truth

    def _refresh_truth(self) -> None:
        assert self._motion.stack is not None and self._motion.stack.truth is not None
        self._truth = dict(self._motion.stack.truth.joint_positions())

    async def _follow_truth(self) -> None:
        while True:
            self._refresh_truth()
            await asyncio.sleep(TRUTH_PERIOD_S)

    async def _watch(self) -> None:
        """Turn a dead vision thread into a supervised failure (FAULT with its reason)."""
        while True:
            if self.pipeline is not None and self.pipeline.error is not None:
                raise RuntimeError(f"vision thread died: {self.pipeline.error}")
            await asyncio.sleep(0.1)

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
