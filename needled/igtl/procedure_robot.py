"""The procedure as the BRP convention sees it (needled/igtl/brp.py's ``Robot``): what a
Slicer message may do to needled, and what needled tells Slicer back."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import TYPE_CHECKING

import numpy as np

from needled.events import EventBus
from needled.igtl import codec
from needled.igtl.brp import Moved, Peer, Refused, StateChanged
from needled.motion import events as motion_events
from needled.procedure.errors import RequestError
from needled.procedure.frames import as_point, pose_from_line
from needled.procedure.machine import STATE_TOPIC, WrongState

if TYPE_CHECKING:
    from needled.procedure.service import ProcedureService

FRAME = "scanner_ras"  # OpenIGTLink (Slicer) speaks RAS


class ProcedureRobot:
    def __init__(self, service: ProcedureService, bus: EventBus) -> None:
        self._service = service
        self._bus = bus

    @property
    def state(self) -> str:
        return self._service.machine.state.value

    @property
    def registered(self) -> bool:
        return self._service.frames.T_robot_ras is not None

    async def stop(self, workphase: str, peer: Peer) -> None:
        await self._service.emergency_stop(
            f"OpenIGTLink {workphase} from {peer.address or 'unknown peer'}",
            "igtl",
            {"interface": "igtl", "address": peer.address, "role": peer.role},
        )

    async def stopped(self) -> None:
        await self._service.shutdown.settled()

    async def register(self, T_scanner_robot_mm: np.ndarray) -> None:
        await self._service.set_registration(np.linalg.inv(T_scanner_robot_mm), "igtl CLB", FRAME)

    async def target(
        self, target_mm: np.ndarray, entry_mm: np.ndarray | None
    ) -> tuple[np.ndarray, str]:
        svc = self._service
        entry = None if entry_mm is None else as_point(entry_mm)
        try:
            plan = await svc.submit_target(FRAME, as_point(target_mm), entry, None, "igtl")
        except (WrongState, RequestError) as exc:
            raise Refused(codec.STATUS_NOT_READY, "NOT_READY", str(exc)) from None
        if not plan.reachable:
            raise Refused(codec.STATUS_CONFIG_ERROR, "UNREACHABLE", plan.step_plan.reason, sub=3)
        line = svc.needle.line_mm(plan.step_plan.joints)
        if line is None:
            raise Refused(codec.STATUS_UNKNOWN_ERROR, "NO_LINE", "the plan has no needle line")
        top, bottom = line
        pose_robot = pose_from_line(np.asarray(plan.target_robot_mm), bottom - top)
        return svc.frames.to_scanner(pose_robot, FRAME), (
            f"plan {plan.plan_id}: the clinician approves the move at the panel"
        )

    async def needle_pose(self, T_scanner_needle_mm: np.ndarray, peer: Peer) -> str:
        """The needle as the scanner saw it (a confirmation scan): journaled with where its
        tip lies from the current plan's target, in the robot frame."""
        svc = self._service
        if svc.frames.T_robot_ras is None:
            raise Refused(
                codec.STATUS_ACCESS_DENIED, "NOT_REGISTERED", "no registration: send CLB first"
            )
        T_robot = svc.frames.T_robot_ras @ T_scanner_needle_mm
        tip = T_robot[:3, 3]
        record: dict[str, object] = {
            "address": peer.address,
            "T_scanner_needle_mm": T_scanner_needle_mm.tolist(),
            "tip_robot_mm": tip.tolist(),
            "state": self.state,
        }
        plan = svc.plan
        message = "needle pose recorded (no plan to compare with)"
        if plan is not None:
            error_mm = float(np.linalg.norm(tip - np.asarray(plan.target_robot_mm)))
            record |= {"plan_id": plan.plan_id, "tip_to_target_mm": error_mm}
            message = f"needle tip {error_mm:.2f} mm from plan {plan.plan_id}'s target"
        await svc.journal.append("igtl.needle_pose", record)
        return message

    def position(self) -> np.ndarray | None:
        svc = self._service
        pose = svc.current_needle_pose_robot()
        if pose is None or svc.frames.T_robot_ras is None:
            return pose
        return svc.frames.to_scanner(pose, FRAME)

    async def events(self) -> AsyncIterator[StateChanged | Moved]:
        """Procedure state changes (every one) and the MCU's reports (the latest: one a
        subscriber has not read yet is replaced by the next), as they are published."""
        states = self._bus.subscribe(STATE_TOPIC.name, maxsize=256)
        reports = self._bus.subscribe(motion_events.STATE.name, maxsize=1)
        waiting = {asyncio.ensure_future(s.next_or_none()): s for s in (states, reports)}
        try:
            while waiting:
                done, _ = await asyncio.wait(waiting, return_when=asyncio.FIRST_COMPLETED)
                # A state change first: it says what the position that follows means.
                for future in sorted(done, key=lambda f: waiting[f] is not states):
                    sub = waiting.pop(future)
                    event = future.result()
                    if event is None:
                        continue  # that subscription closed: the bus is going away
                    waiting[asyncio.ensure_future(sub.next_or_none())] = sub
                    if sub is states:
                        c = event.payload
                        yield StateChanged(c.previous, c.state, c.cause)
                    else:
                        yield Moved(event.payload.moving, event.monotonic_s)
        finally:
            for future in waiting:
                future.cancel()
            states.close()
            reports.close()
