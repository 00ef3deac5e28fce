"""The procedure: calibrate → plan → approve → position → insert, with every guard.

Requests come from the API (and the 3D view, OpenIGTLink); each is checked against the
transition table before anything happens, journaled, and answered. Long operations
(calibration, positioning) run as supervised tasks; their outcome fires the next transition.
Every way to a safe state goes through :class:`SafetySupervisor.shutdown` or STOP.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from needled.events import EventBus
from needled.journal import Journal
from needled.kinematics.service import Kinematics
from needled.kinematics.stepplan import StepPlan
from needled.kinematics.steps import StepModel
from needled.lagprobe import LoopLagProbe
from needled.motion import events as motion_events
from needled.motion.component import MotionComponent
from needled.motion.controller import MotionController, MotionError, MoveStopped
from needled.procedure.calibrate import CalibrationError, CalibrationResult, Calibrator
from needled.procedure.machine import MOVING, ProcedureMachine, State, WrongState
from needled.procedure.observe import JointObserver, MeasurementError
from needled.procedure.position import (
    Positioner,
    PositioningError,
    PositionResult,
    camera_counts,
)
from needled.procedure.safety import (
    FreshnessMonitor,
    LoopLagMonitor,
    SafetySupervisor,
    ThresholdMonitor,
)
from needled.procedure.settings import ProcedureConfig
from needled.sim.needle import SimNeedle
from needled.supervisor import Supervisor

log = logging.getLogger(__name__)


class RequestError(Exception):
    """A request that is well-formed but cannot be served (the API answers 409)."""


@dataclass(frozen=True)
class Plan:
    plan_id: str
    created_unix_s: float
    frame: str
    target_robot_mm: tuple[float, float, float]
    entry_robot_mm: tuple[float, float, float] | None
    step_plan: StepPlan = field(repr=False)

    @property
    def reachable(self) -> bool:
        return self.step_plan.reachable

    def as_dict(self) -> dict[str, Any]:
        sp = self.step_plan
        out: dict[str, Any] = {
            "plan_id": self.plan_id,
            "created_unix_s": self.created_unix_s,
            "frame": self.frame,
            "target_robot_mm": list(self.target_robot_mm),
            "entry_robot_mm": list(self.entry_robot_mm) if self.entry_robot_mm else None,
            "reachable": sp.reachable,
            "reason": sp.reason or None,
        }
        if sp.reachable:
            out.update(
                steps={str(c): s for c, s in sp.steps.items()},
                joints=_joint_values(sp.joints),
                insertion_depth_mm=round(sp.insertion_depth_mm, 4),
                predicted_tip_error_mm=round(sp.tip_error_mm, 4),
                # Only a line request has an entry point to deviate from.
                entry_deviation_mm=None
                if self.entry_robot_mm is None or math.isnan(sp.entry_deviation_mm)
                else round(sp.entry_deviation_mm, 4),
            )
        return out


def pose_from_line(point_mm: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """4 x 4 pose: origin at ``point_mm``, z along ``direction`` (normalised here)."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, np.cross(z, x), z, point_mm
    return m


def _from_ras(frame: str) -> np.ndarray:
    """T_ras_<frame>: LPS and RAS differ by the sign of x and y."""
    if frame == "scanner_lps":
        return np.diag([-1.0, -1.0, 1.0, 1.0])
    if frame == "scanner_ras":
        return np.eye(4)
    raise RequestError(f"unknown frame {frame!r}")


def _joint_values(joints: dict[str, float]) -> dict[str, float]:
    """Joint values with their unit in the key (``Joint_0_rad``, ``Joint_1_1_mm``)."""
    out = {}
    for name, v in joints.items():
        if name in ("Joint_0", "Joint_2_1", "Joint_2_2"):
            out[f"{name}_rad"] = round(v, 6)
        else:
            out[f"{name}_mm"] = round(v * 1000.0, 4)
    return out


class ProcedureService:
    name = "procedure"

    def __init__(
        self,
        cfg: ProcedureConfig,
        machine: ProcedureMachine,
        kinematics: Kinematics,
        motion: MotionComponent,
        journal: Journal,
        bus: EventBus,
        supervisor: Supervisor,
        lag_probe: LoopLagProbe,
        latest_frame_s: Any = None,
        sim_needle: SimNeedle | None = None,
        latest_joints: Callable[[], tuple[float, dict[str, float]] | None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.machine = machine
        self._kin = kinematics
        self._motion = motion
        self._journal = journal
        self._bus = bus
        self._supervisor = supervisor
        self._observer = JointObserver(bus)
        self._sim_needle = sim_needle
        self.plan: Plan | None = None
        self.calibration: CalibrationResult | None = None
        self.calibration_error: str | None = None
        self.last_position: PositionResult | None = None
        self.true_tip_mm: tuple[float, float, float] | None = None
        # T_robot_scanner_ras (mm): set by a fiducial registration or by OpenIGTLink CLB.
        self.registration: np.ndarray | None = None
        self.registration_info: dict[str, Any] | None = None
        self._task: asyncio.Task[Any] | None = None
        self._base: StepModel | None = None
        # (loop time received, counts) of the MCU's STATE reports: 50 Hz for 2 s.
        self._mcu_history: deque[tuple[float, dict[int, int]]] = deque(maxlen=100)
        self._latest_joints = latest_joints
        monitors: list[Any] = [LoopLagMonitor(lag_probe, cfg.loop_lag_limit_ms)]
        if latest_frame_s is not None:
            monitors.append(
                FreshnessMonitor("camera", latest_frame_s, cfg.camera_max_age_ms, "camera frame")
            )
        if latest_joints is not None and cfg.following_error_max_steps is not None:
            monitors.append(
                ThresholdMonitor(
                    "following_error",
                    self.following_error_steps,
                    cfg.following_error_max_steps,
                    "camera vs MCU following error",
                    "steps",
                    # Only once calibrated: before that the camera's zero is unknown.
                    active_in=frozenset({State.POSITIONING}),
                )
            )
        self.safety = SafetySupervisor(machine, self._halt, monitors)
        self._latest_frame_s = latest_frame_s

    def following_error_steps(self) -> float | None:
        """Largest gap (steps) between where the camera saw a joint and where the MCU said
        its motor was when that frame was captured: comparing with the MCU's latest count
        instead would count the camera's latency as error."""
        stack = self._motion.stack
        latest = self._latest_joints() if self._latest_joints is not None else None
        if stack is None or latest is None or not self.controller.calibrated:
            return None
        capture_s, seen = latest
        counts = self._mcu_counts_at(capture_s)
        if counts is None:
            return None
        cam = camera_counts(self.controller.steps, seen)
        gaps = [abs(counts[c] - v) for c, v in cam.items() if c in counts]
        return max(gaps) if gaps else None

    # ----------------------------------------------------------------- lifecycle
    async def start(self) -> None:
        self._base = self._kin.steps
        self._supervisor.spawn("procedure.safety", self.safety.run())
        self._supervisor.spawn("procedure.motion_faults", self._follow_motion_faults())
        self._supervisor.spawn("procedure.mcu_faults", self._follow_mcu_faults())

    async def stop(self) -> None:
        if self._task is not None and not self._task.done():
            self._task.cancel()

    def health(self) -> dict[str, Any]:
        return {"ok": self.machine.state != State.FAULT, "detail": self.machine.state.value}

    @property
    def controller(self) -> MotionController:
        if self._motion.stack is None:
            raise RequestError("motion is not running")
        return self._motion.stack.controller

    async def _halt(self, reason: str) -> None:
        if self._motion.stack is None:
            return
        try:
            await self.controller.halt()
        except MotionError as exc:
            # Undeliverable (link down): the MCU's own watchdog stops every channel within
            # 500 ms of the host's last frame. Never let this end the caller's task.
            log.error("halt not delivered", extra={"reason": str(exc)})

    async def _follow_motion_faults(self) -> None:
        sub = self._bus.subscribe(motion_events.FAULT.name)
        async for event in sub:
            fault: motion_events.MotionFault = event.payload
            moving = self.machine.state in MOVING
            if fault.position_lost:
                await self.machine.lose_position(f"motion: {fault.reason}")
            if moving:
                await self.safety.shutdown(fault.reason, "motion")

    def _mcu_counts_at(self, t_s: float) -> dict[int, int] | None:
        """The MCU's reported counts nearest to loop time ``t_s`` (from the last 2 s)."""
        if not self._mcu_history:
            return None
        received_s, counts = min(self._mcu_history, key=lambda h: abs(h[0] - t_s))
        return counts if abs(received_s - t_s) < 0.1 else None

    async def _follow_mcu_faults(self) -> None:
        """Faults the MCU latches on its own (e-stop button, watchdog), moving or not; and
        the history of reported counts the following-error monitor compares against."""
        sub = self._bus.subscribe(motion_events.STATE.name, maxsize=64)
        previous: frozenset[str] = frozenset()
        async for event in sub:
            state: motion_events.McuState = event.payload
            self._mcu_history.append((state.received_s, dict(enumerate(state.position_steps))))
            faults = frozenset(state.faults)
            new = faults - previous
            previous = faults
            if not new or self.machine.state in (State.FAULT, State.ESTOP):
                continue
            if "ESTOP" in new:
                self.machine.latch_now("estop", "e-stop button pressed (MCU input)", "mcu")
                await self.machine.flush()
            else:
                await self.safety.shutdown(f"MCU fault: {', '.join(sorted(new))}", "mcu")

    def _spawn(self, name: str, coro: Any) -> None:
        self._task = self._supervisor.spawn(name, coro, forever=False)

    # ----------------------------------------------------------------- STOP / reset
    async def emergency_stop(self, reason: str, actor: str) -> None:
        """STOP: ESTOP at once (no request can start a move after this line), then halt."""
        self.machine.latch_now("estop", reason, actor)
        try:
            await self._halt(reason)
        except MotionError as exc:
            # The MCU's own watchdog stops it within 500 ms of the host going quiet; say so.
            log.error("STOP not delivered", extra={"reason": str(exc)})
        await self.machine.flush()

    async def reset(self, actor: str) -> None:
        if self.machine.state not in (State.FAULT, State.ESTOP):
            raise WrongState(self.machine.state, "reset")
        if self._motion.stack is not None and self._motion.stack.link.connected.is_set():
            # Clears the host's latch and the MCU's (refused while the e-stop is pressed).
            await self.controller.reset_fault()
        if self._motion.stack is not None and not self.controller.calibrated:
            self.machine.position_known = False
        self.plan = None
        await self.machine.reset(actor)

    # ----------------------------------------------------------------- calibration
    def _require_motion_ready(self) -> None:
        """Refuse to start a move that the safety monitors would stop at once."""
        if self._motion.stack is None or not self._motion.stack.link.connected.is_set():
            raise RequestError("the MCU is not connected")
        if self.controller.fault is not None:
            raise RequestError(f"motion fault latched: {self.controller.fault}; reset first")
        if self._latest_frame_s is None:
            raise RequestError("no camera configured: calibration and positioning need it")
        seen = self._latest_frame_s()
        age_ms = None if seen is None else (asyncio.get_running_loop().time() - seen) * 1e3
        if age_ms is None or age_ms > self.cfg.camera_max_age_ms:
            raise RequestError(
                "the camera is not streaming yet"
                if age_ms is None
                else f"the camera's last frame is {age_ms:.0f} ms old"
            )

    async def start_calibration(self, actor: str) -> None:
        if not self.machine.can("calibrate"):
            raise WrongState(self.machine.state, "calibrate")
        stack = self._motion.stack
        if stack is not None and stack.link.connected.is_set() and self.controller.fault:
            # The procedure was reset by a clinician while the MCU was unreachable; this
            # clinician request clears the motion latch that reset could not (refused by the
            # MCU while its e-stop is pressed).
            await self.controller.reset_fault()
        self._require_motion_ready()
        await self.machine.fire("calibrate", f"requested by {actor}", actor)
        self.plan = None
        self.calibration_error = None
        self._spawn("procedure.calibration", self._calibrate())

    async def _calibrate(self) -> None:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        model = self._kin.model
        assert model is not None and self._kin.steps is not None
        revolute = frozenset(n for n, j in model.joints.items() if j.kind == "revolute")
        try:
            calibrator = Calibrator(
                self.controller, self._observer, self._base_steps(), self.cfg, revolute
            )
            result = await calibrator.run(t0)
        except MoveStopped:
            return  # STOP or a fault ended it; that path has set the state
        except (CalibrationError, MeasurementError, MotionError) as exc:
            self.calibration_error = str(exc)
            await self._journal.append("calibration.failed", {"reason": str(exc)})
            if self.machine.state == State.CALIBRATING:
                try:
                    await self._halt(str(exc))
                finally:
                    await self.machine.fire("calibration_failed", str(exc))
            return
        self.calibration = result
        self._kin.use_step_model(self.controller.steps)
        await self._journal.append("calibration.result", result.as_dict())
        if self.machine.state == State.CALIBRATING:
            await self.machine.fire("calibration_done", "zeros verified and set")

    def _base_steps(self) -> StepModel:
        # Always calibrate from the configured model, never from an earlier calibration.
        if self._base is None:
            raise RequestError("kinematics not started")
        return self._base

    # ----------------------------------------------------------------- planning
    async def submit_target(
        self,
        frame: str,
        target_mm: tuple[float, float, float],
        entry_mm: tuple[float, float, float] | None,
        rule: str | None,
        actor: str,
    ) -> Plan:
        if frame != "robot":
            target_mm = self.scanner_to_robot_point(target_mm, frame)
            if entry_mm is not None:
                entry_mm = self.scanner_to_robot_point(entry_mm, frame)
        if not self.machine.can("plan"):
            raise WrongState(self.machine.state, "plan")
        current = None
        if self._motion.stack is not None:
            current = self.controller.reported_joints()
        if entry_mm is None:
            step_plan = await self._kin.plan_target(target_mm, current, rule)
        else:
            step_plan = await self._kin.plan_line(target_mm, entry_mm, current)
        plan = Plan(uuid.uuid4().hex[:12], time.time(), frame, target_mm, entry_mm, step_plan)
        await self._journal.append(
            "plan.created" if plan.reachable else "plan.unreachable",
            {**plan.as_dict(), "actor": actor},
        )
        if plan.reachable:
            await self.machine.fire("plan", f"plan {plan.plan_id} by {actor}", actor)
            self.plan = plan
        return plan

    async def cancel_plan(self, plan_id: str, actor: str) -> None:
        self._current(plan_id)
        await self.machine.fire("cancel_plan", f"plan {plan_id} cancelled by {actor}", actor)
        self.plan = None

    def _current(self, plan_id: str) -> Plan:
        if self.plan is None or self.plan.plan_id != plan_id:
            current = self.plan.plan_id if self.plan else "none"
            raise RequestError(f"plan {plan_id!r} is not the current plan (current: {current})")
        return self.plan

    # ----------------------------------------------------------------- registration
    def set_registration(self, T_robot_scanner_mm: np.ndarray, source: str, frame: str) -> None:
        """Load ``T_robot_<frame>`` (4 x 4, mm); stored as robot <- scanner RAS."""
        m = np.asarray(T_robot_scanner_mm, dtype=float)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise ValueError("a registration is a finite 4 x 4 matrix")
        r = m[:3, :3]
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
            raise ValueError("the registration's rotation is not a proper rotation")
        self.registration = m @ _from_ras(frame)
        self.registration_info = {"source": source, "frame": frame, "time_unix_s": time.time()}
        self._supervisor.spawn(
            "journal_registration",
            self._journal.append(
                "registration.loaded",
                {**self.registration_info, "T_robot_scanner_ras": self.registration.tolist()},
            ),
            forever=False,
        )

    def scanner_to_robot_point(
        self, point_mm: tuple[float, float, float], frame: str
    ) -> tuple[float, float, float]:
        if self.registration is None:
            raise RequestError(
                f"frame {frame!r} needs a registration to the robot; none is loaded "
                "(register first, or send coordinates in the robot frame)"
            )
        p = self.registration @ _from_ras(frame) @ np.array([*point_mm, 1.0])
        return (float(p[0]), float(p[1]), float(p[2]))

    def robot_to_scanner(self, pose_robot: np.ndarray, frame: str) -> np.ndarray:
        if self.registration is None:
            raise RequestError("no registration loaded")
        return np.asarray(
            np.linalg.inv(_from_ras(frame)) @ np.linalg.inv(self.registration) @ pose_robot
        )

    def needle_line_mm(self, joints: dict[str, float]) -> tuple[np.ndarray, np.ndarray] | None:
        """Top guide and nominal tip (robot frame, mm) of the needle at ``joints``."""
        model, ik = self._kin.model, self._kin.ik
        if model is None or ik is None:
            return None
        g = ik.geo
        full = dict(joints)
        if "Joint_3_2" not in full and "Joint_3_1" in full:
            # The passive bottom slider follows the needle's lateral offset from the top.
            lateral_m = g.s_y_top * full["Joint_3_1"] + g.top_v0_m
            full["Joint_3_2"] = g.s_y_bot * (lateral_m - g.bot_v0_m)
        pts = model.needle_points_m(model.q_from_joints(full))
        return pts["top_guide"] * 1e3, pts["bottom_guide"] * 1e3

    def current_needle_pose_robot(self) -> np.ndarray | None:
        """The needle line where it crosses the skin (z = 0), z axis into the patient."""
        if self._motion.stack is None or not self.controller.calibrated:
            return None
        joints = self.controller.reported_joints()
        line = None if joints is None else self.needle_line_mm(joints)
        if line is None:
            return None
        top, bottom = line
        d = bottom - top
        at_skin = top + d * (top[2] / (top[2] - bottom[2])) if top[2] != bottom[2] else top
        return pose_from_line(at_skin, d)

    # ----------------------------------------------------------------- positioning
    async def approve(self, plan_id: str, actor: str) -> None:
        plan = self._current(plan_id)
        if not self.machine.can("approve"):
            raise WrongState(self.machine.state, "approve")
        self._require_motion_ready()
        if not self.controller.calibrated:
            raise RequestError("the robot is not calibrated")
        await self.machine.fire("approve", f"plan {plan_id} approved by {actor}", actor)
        self._spawn("procedure.positioning", self._position(plan))

    async def _position(self, plan: Plan) -> None:
        try:
            result = await Positioner(self.controller, self._observer, self.cfg).run(plan.step_plan)
        except MoveStopped:
            if self.machine.state == State.POSITIONING:
                await self.machine.fire("positioning_stopped", "move ended early")
            return
        except (PositioningError, MeasurementError, MotionError) as exc:
            await self._journal.append("positioning.failed", {"reason": str(exc)})
            if self.machine.state == State.POSITIONING:
                await self.safety.shutdown(str(exc), "positioning")
            return
        self.last_position = result
        await self._journal.append(
            "positioning.result", {"plan_id": plan.plan_id, **result.as_dict()}
        )
        if self.machine.state == State.POSITIONING:
            await self.machine.fire("positioning_done", f"plan {plan.plan_id} reached")

    # ----------------------------------------------------------------- insertion
    def guidance(self) -> dict[str, Any]:
        """What the clinician needs to push the needle: the depth, from the skin and guide."""
        if self.plan is None or self.machine.state not in (
            State.POSITIONED,
            State.INSERTING,
            State.INSERTED,
        ):
            return {"active": False}
        sp = self.plan.step_plan
        top_to_tip = self._top_to_tip_m(sp) * 1000.0
        return {
            "active": True,
            "plan_id": self.plan.plan_id,
            "insertion_depth_mm": round(sp.insertion_depth_mm, 2),
            "push_from_top_guide_mm": round(top_to_tip, 2),
            # No needle-hub marker on this robot yet: depth is not measured live.
            "measured_depth_mm": None,
        }

    def _top_to_tip_m(self, sp: StepPlan) -> float:
        model = self._kin.model
        assert model is not None
        pts = model.needle_points_m(model.q_from_joints(sp.joints))
        return float(np.linalg.norm(pts["needle_tip_1"] - pts["top_guide"]))

    async def insertion(self, action: str, actor: str) -> None:
        trigger = {
            "start": "insert",
            "complete": "insertion_complete",
            "retract": "retract",
            # Out of the patient: READY, or UNCALIBRATED if the zero was lost meanwhile.
            "retracted": "retraction_done"
            if self.machine.position_known
            else "retraction_done_uncalibrated",
        }[action]
        if not self.machine.can(trigger):
            raise WrongState(self.machine.state, trigger)
        if trigger == "insertion_complete":
            await self._record_final_needle(actor)
        await self.machine.fire(trigger, f"{action} confirmed by {actor}", actor)
        if trigger.startswith("retraction_done"):
            self.plan = None
            self.true_tip_mm = None

    async def _record_final_needle(self, actor: str) -> None:
        assert self.plan is not None
        sp = self.plan.step_plan
        record: dict[str, Any] = {
            "plan_id": self.plan.plan_id,
            "target_robot_mm": list(self.plan.target_robot_mm),
            "predicted_tip_error_mm": sp.tip_error_mm,
            "actor": actor,
        }
        truth = self._sim_truth_tip_mm(sp)
        if truth is not None:
            self.true_tip_mm = truth
            record["sim_true_tip_mm"] = list(truth)
            record["sim_true_error_mm"] = float(
                np.linalg.norm(np.subtract(truth, self.plan.target_robot_mm))
            )
        await self._journal.append("needle.final", record)

    def _sim_truth_tip_mm(self, sp: StepPlan) -> tuple[float, float, float] | None:
        """Where the simulated hand insertion really put the tip (truth), robot frame mm."""
        stack = self._motion.stack
        if self._sim_needle is None or stack is None or stack.truth is None:
            return None
        # The true motor positions, with the passive slider solved from them (not planned).
        planned = {j: v for j, v in sp.joints.items() if j != "Joint_3_2"}
        line = self.needle_line_mm({**planned, **stack.truth.joint_positions()})
        assert line is not None
        top_m, bottom_m = line[0] / 1e3, line[1] / 1e3
        tip = self._sim_needle.insert(top_m, bottom_m, self._top_to_tip_m(sp))
        return (float(tip[0] * 1e3), float(tip[1] * 1e3), float(tip[2] * 1e3))
