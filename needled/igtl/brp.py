"""The BRP robot convention on top of the procedure: what 3D Slicer's messages do here.

- ``CMD`` workphases: START_UP, PLANNING, CALIBRATION (the scanner registration phase, not
  robot zeroing: nothing moves), TARGETING and MANUAL are acknowledged with the state;
  STOP and EMERGENCY stop the robot; MOVE_TO_TARGET is refused: only the clinician at the
  panel approves a move.
- ``CLB``: the robot's base frame in scanner RAS (``T_scanner_robot``): the registration.
- ``TGT``: a target pose in scanner RAS. Its translation is the target; its z axis the
  needle's insertion direction, unless the rotation is the identity, which asks the robot to
  choose the line (target only). Answered with ``REACHABLE_TARGET``: the planned needle pose
  (tip at the target, z along the needle, pointing into the patient) in scanner RAS.
- ``CURRENT_POSITION``: the needle line's pose at the skin, from the MCU's reported steps.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from needled.igtl import codec
from needled.igtl.server import Reply
from needled.procedure.errors import RequestError
from needled.procedure.frames import pose_from_line
from needled.procedure.machine import WrongState

if TYPE_CHECKING:
    from needled.procedure.service import ProcedureService

ACK_ONLY = {"START_UP", "PLANNING", "CALIBRATION", "TARGETING", "MANUAL"}
# A direction this close to the identity's z counts as "no direction given".
_IDENTITY_TOL = 1e-9


class BrpHandler:
    def __init__(self, service: ProcedureService) -> None:
        self._service = service

    async def command(self, workphase: str, peer: str = "", role: str = "planner") -> Reply:
        svc = self._service
        if workphase in ("STOP", "EMERGENCY"):
            await svc.emergency_stop(
                f"OpenIGTLink {workphase} from {peer or 'unknown peer'}",
                "igtl",
                {"interface": "igtl", "address": peer, "role": role},
            )
            return Reply(message=f"stopped: {svc.machine.state.value}")
        if workphase == "MOVE_TO_TARGET":
            return Reply(
                codec.STATUS_ACCESS_DENIED,
                "APPROVAL_REQUIRED",
                "the clinician approves moves at the needled panel",
            )
        if workphase in ACK_ONLY:
            return Reply(message=svc.machine.state.value)
        return Reply(codec.STATUS_UNKNOWN_INSTRUCTION, "UNKNOWN_WORKPHASE", workphase)

    async def registration(self, T_scanner_robot_mm: np.ndarray) -> Reply:
        try:
            await self._service.set_registration(
                np.linalg.inv(T_scanner_robot_mm), "igtl CLB", "scanner_ras"
            )
        except ValueError as exc:
            return Reply(codec.STATUS_CONFIG_ERROR, "BAD_REGISTRATION", str(exc))
        return Reply(message="registration loaded")

    async def target(self, T: np.ndarray) -> tuple[np.ndarray | None, Reply]:
        svc = self._service
        target = T[:3, 3]
        entry = None
        if not np.allclose(T[:3, :3], np.eye(3), atol=_IDENTITY_TOL):
            entry = target - 50.0 * T[:3, 2] / np.linalg.norm(T[:3, 2])
        try:
            t = (float(target[0]), float(target[1]), float(target[2]))
            e = None if entry is None else (float(entry[0]), float(entry[1]), float(entry[2]))
            plan = await svc.submit_target("scanner_ras", t, e, None, "igtl")
        except (WrongState, RequestError) as exc:
            return None, Reply(codec.STATUS_NOT_READY, "NOT_READY", str(exc))
        if not plan.reachable:
            return None, Reply(codec.STATUS_CONFIG_ERROR, "UNREACHABLE", plan.step_plan.reason)
        line = svc.needle.line_mm(plan.step_plan.joints)
        assert line is not None
        top, bottom = line
        pose_robot = pose_from_line(np.asarray(plan.target_robot_mm), bottom - top)
        return svc.frames.to_scanner(pose_robot, "scanner_ras"), Reply(
            message=f"plan {plan.plan_id}: approve at the panel"
        )

    def current_position(self) -> np.ndarray | None:
        svc = self._service
        pose = svc.current_needle_pose_robot()
        if pose is None:
            return None
        if svc.frames.T_robot_ras is None:
            return pose
        return svc.frames.to_scanner(pose, "scanner_ras")
