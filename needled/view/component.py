"""The 3D view as a daemon component: it follows the bus, never asks anyone for state.

- ``vision.joints``: the measured robot (the camera's valid readings, passive joints solved
  from the needle line they hold), at most ``MEASURED_HZ``, and the camera's frustum where
  its own marker measurements put it;
- ``procedure.plan``: the planned needle line, target, entry, depth, the workspace at the
  plan's depth, and the commanded pose as a ghost; cleared with the plan;
- ``procedure.state``: the needle as inserted (INSERTING / INSERTED: along the planned line
  to the planned depth; the view has no needle measurement).

Its STOP button hands the request to the daemon loop, which takes the one shutdown path.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import Any

import cv2
import numpy as np

from needled.events import EventBus
from needled.kinematics.needle_line import NeedleLine
from needled.kinematics.service import Kinematics
from needled.kinematics.workspace import sample_tips
from needled.procedure.machine import STATE_TOPIC, State
from needled.procedure.plan import PLAN_TOPIC, Plan
from needled.view.scene import RequestHandler, RobotScene
from needled.vision.markers import MarkerModel
from needled.vision.pipeline import VISION_JOINTS

log = logging.getLogger(__name__)

MEASURED_HZ = 10.0
# Tip samples for the reachable region at a plan's depth (vectorised: a few ms).
WORKSPACE_SAMPLES = 4000
NEEDLE_STATES = (State.INSERTING, State.INSERTED)


class ViewComponent:
    name = "view"

    def __init__(
        self,
        kinematics: Kinematics,
        bus: EventBus,
        host: str,
        port: int,
        on_request: RequestHandler,
    ) -> None:
        self._kinematics = kinematics
        self._bus = bus
        self.host, self.port = host, port
        self._on_request = on_request
        self.scene: RobotScene | None = None
        self._line: NeedleLine | None = None
        self._markers: MarkerModel | None = None
        self._plan: Plan | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self.updates = 0  # measured poses pushed (tests, health)
        self._last_measured_s = 0.0

    async def start(self) -> None:
        model = self._kinematics.model
        if model is None:
            raise RuntimeError("the 3D view needs the kinematics component started first")
        self._line = NeedleLine(self._kinematics)
        self._markers = MarkerModel.from_robot_model(model)
        # Subscribed before the scene exists: nothing published meanwhile is missed.
        subs = (
            self._bus.subscribe(VISION_JOINTS.name, maxsize=4),
            self._bus.subscribe(PLAN_TOPIC.name, maxsize=16),
            self._bus.subscribe(STATE_TOPIC.name, maxsize=16),
        )
        self.scene = RobotScene(self._kinematics.cfg, model, self.host, self.port, self._on_request)
        await self.scene.start()
        for name, sub, handle in zip(
            ("measured", "plan", "state"),
            subs,
            (self._measured, self._planned, self._state),
            strict=True,
        ):
            self._tasks.append(asyncio.create_task(self._follow(sub, handle), name=f"view.{name}"))

    async def _follow(self, sub: Any, handle: Any) -> None:
        async for event in sub:
            try:
                handle(event.payload)
            except Exception:  # a view that cannot draw must never stop the daemon
                log.exception("3D view update failed")

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        self._tasks.clear()
        if self.scene is not None:
            await self.scene.stop()
            self.scene = None

    # ----------------------------------------------------------------- handlers
    def _measured(self, m: Any) -> None:
        now = asyncio.get_running_loop().time()
        if now - self._last_measured_s < 1.0 / MEASURED_HZ or self.scene is None:
            return
        actuated = {r.joint: r.q for r in m.joints if r.measured}
        if not actuated:
            return
        self._last_measured_s = now
        full = self._full_joints(actuated)
        self.scene.set_measured_joints(full)
        self.updates += 1
        pose = self._camera_pose(m, full)
        if pose is not None and m.intrinsics is not None:
            intr = m.intrinsics
            fov_rad = 2.0 * float(np.arctan2(intr.height_px / 2.0, intr.fy_px))
            self.scene.set_camera(pose[0], pose[1], fov_rad, intr.width_px / intr.height_px)

    def _camera_pose(
        self, m: Any, joints: dict[str, float]
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Where the camera is in the robot frame, as its own measurements say: the rigid
        fit (Kabsch) of the seen markers' camera-frame centres to where the URDF puts them
        at the measured joints. None with fewer than three seen markers."""
        if self._markers is None:
            return None
        hidden = set(m.markers_hidden)
        seen = [(n, x, y, z) for n, x, y, z in m.marker_points_mm if n not in hidden]
        if len(seen) < 3:
            return None
        model_m = self._markers.centres_m(joints)
        pairs = [(model_m[n], np.array([x, y, z]) / 1e3) for n, x, y, z in seen if n in model_m]
        if len(pairs) < 3:
            return None
        p = np.array([a for a, _ in pairs])
        q = np.array([b for _, b in pairs])
        pc, qc = p.mean(axis=0), q.mean(axis=0)
        u, _, vt = np.linalg.svd((q - qc).T @ (p - pc))
        d = np.sign(np.linalg.det(vt.T @ u.T))
        r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
        return r, pc - r @ qc

    def _full_joints(self, actuated: dict[str, float]) -> dict[str, float]:
        """The passive joints solved from the line the actuated ones hold, the needle tip at
        the skin; the actuated joints alone when no line is solvable."""
        ik = self._kinematics.ik
        line = self._line.line_mm(actuated) if self._line is not None else None
        if ik is None or line is None:
            return actuated
        top, bottom = line
        dz = bottom[2] - top[2]
        if dz >= -1e-9:
            return actuated
        at_skin = top + (bottom - top) * ((-1.0 - top[2]) / dz)
        r = ik.solve_line(at_skin, top, check_collision=False)
        return {**r.joints, **actuated} if r.reachable else actuated

    def _planned(self, change: Any) -> None:
        plan: Plan | None = change.plan
        self._plan = plan if plan is not None and plan.reachable else None
        scene = self.scene
        if scene is None:
            return
        if self._plan is None:
            scene.set_plan(None)
            scene.set_commanded_joints(None)
            scene.set_needle(None)
            return
        sp = self._plan.step_plan
        line = self._line.line_mm(sp.joints) if self._line is not None else None
        scene.set_plan(
            self._plan.target_robot_mm,
            self._plan.entry_robot_mm,
            line_mm=line,
            depth_mm=sp.insertion_depth_mm,
            workspace_mm=self._workspace_outline(sp.insertion_depth_mm),
        )
        scene.set_commanded_joints(sp.joints)

    def _workspace_outline(self, depth_mm: float) -> np.ndarray | None:
        """The reachable tips at the plan's depth: their convex outline (mm, closed)."""
        ik = self._kinematics.ik
        if ik is None or not np.isfinite(depth_mm):
            return None
        tips = sample_tips(ik, depth_mm, WORKSPACE_SAMPLES)
        if len(tips) < 3:
            return None
        hull = cv2.convexHull(tips[:, :2].astype(np.float32)).reshape(-1, 2)
        z = np.full((len(hull), 1), float(np.mean(tips[:, 2])))
        return np.hstack([hull.astype(np.float64), z])

    def _state(self, change: Any) -> None:
        scene, plan = self.scene, self._plan
        if scene is None:
            return
        if change.state in NEEDLE_STATES and plan is not None and self._line is not None:
            line = self._line.line_mm(plan.step_plan.joints)
            scene.set_needle(None if line is None else (line[0], plan.target_robot_mm))
        elif change.state not in NEEDLE_STATES and change.state != State.RETRACTED:
            scene.set_needle(None)

    def health(self) -> dict[str, Any]:
        up = self.scene is not None and self.scene.running
        port = self.scene.port if self.scene is not None else self.port  # 0: as bound
        return {"ok": up, "detail": f"http://{self.host}:{port}" if up else "down"}
