"""The BRP robot convention (ProstateBRP's BRPRobotComm, which 3D Slicer's robot modules
speak), on a robot that only the clinician at the panel may move.

Workphases: ``CMD_<id>`` STRING whose text is START_UP, PLANNING, CALIBRATION, TARGETING,
MOVE_TO_TARGET, MANUAL, STOP or EMERGENCY. It is answered as the reference robot answers it:
the ``ACK_<id>`` STRING (the text echoed), a ``CURRENT_STATUS`` STATUS whose error name is
the workphase entered, then a STATUS named after the workphase whose code says whether the
robot is ready for it:

- START_UP, PLANNING, CALIBRATION: OK (nothing moves; CALIBRATION is the scanner
  registration phase, not the robot's zeroing); START_UP is NOT_READY while FAULT or ESTOP
  latches the robot.
- TARGETING: ACCESS_DENIED until the robot is zeroed and a registration (CLB) is loaded;
  NOT_READY while latched or with a needle in the patient.
- MOVE_TO_TARGET: the move is the clinician's: OK once the robot is in the targeting
  position, NOT_READY while the plan awaits approval or the robot moves, ACCESS_DENIED with
  no plan. CURRENT_POSITION follows.
- MANUAL: ACCESS_DENIED (no jogging from the network).
- STOP, EMERGENCY: the robot stops (the one shutdown path), then OK.

Transforms (all in scanner RAS, mm), each echoed as ``ACK_<id>`` first:

- ``CLB_<id>``: the robot's base frame in the scanner (``T_scanner_robot``); STATUS
  ``CALIBRATION``.
- ``TGT_<id>``: a target pose: its translation the target, its z axis the insertion
  direction unless the rotation is the identity (then the robot chooses the line). STATUS
  ``TARGET``, then ``REACHABLE_TARGET``: the planned needle pose (tip at the target, z
  along the needle into the patient). Unreachable: STATUS ``TARGET`` CONFIG_ERROR, subcode 3
  as the reference, with the planner's reason, and no pose.
- ``NPOS_<id>`` / ``NPOSE_<id>``: the needle as the scanner sees it; journaled, answered
  with its tip's distance from the plan's target.

Queries: STRING ``CURRENT_POSITION`` (the TRANSFORM, then ``IS_IN_TARGETING_POS`` and
``HAS_REACHED_TARGET`` as "0"/"1" STRINGs), ``CURRENT_STATUS`` (STATUS named after the
workphase), ``IS_IN_TARGETING_POS``, ``HAS_REACHED_TARGET``; GET_TRANS / GET_TRANSFOR (the
12-byte type field's spelling of GET_TRANSFORM) and GET_STATUS. ``RETRACT_NEEDLE``: the
needle is withdrawn by hand, so it is answered ``ACK_RETRACT_NEEDLE`` then
``RETRACT_NEEDLE`` NOT_READY while the needle is in, and ``RETRACT_NEEDLE`` OK is pushed
when the clinician confirms the retraction at the panel.

Pushed to every client: a ``CURRENT_STATUS`` STATUS on every procedure state change (its
error name the new state, PANICK_MODE for FAULT and ESTOP, its message the cause: an
approval says who approved), with ``STOP`` / ``EMERGENCY`` when the robot latches;
``CURRENT_POSITION`` at ``position_push_hz`` while the motors move or the robot is
POSITIONING (the camera's checks between steps included), and once when the motors stop;
``MOVE_TO_TARGET`` OK with the flags on arrival; ``HAS_REACHED_TARGET`` "1" at INSERTED.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from needled.igtl import codec
from needled.procedure.transitions import LATCHED, NEEDLE_IN

WORKPHASES = (
    "START_UP",
    "PLANNING",
    "CALIBRATION",
    "TARGETING",
    "MOVE_TO_TARGET",
    "MANUAL",
    "STOP",
    "EMERGENCY",
)
STOPPING = frozenset({"STOP", "EMERGENCY"})
# What an observer may send beyond queries: STOP (anyone who can see the robot may stop it).
QUERIES = frozenset(
    {"CURRENT_POSITION", "CURRENT_STATUS", "IS_IN_TARGETING_POS", "HAS_REACHED_TARGET"}
)
GET_TRANSFORM = frozenset({"GET_TRANS", "GET_TRANSFOR"})
# Procedure states as BRP sees them, by name (the transition table's sets, and two of its own).
LATCHED_STATES = frozenset(s.value for s in LATCHED)
NEEDLE_IN_STATES = frozenset(s.value for s in NEEDLE_IN)
AT_TARGET_STATES = frozenset({"POSITIONED", "INSERTING", "INSERTED"})
ZEROED_STATES = frozenset({"READY", "PLANNED", "POSITIONING", "POSITIONED", "IDENTIFYING"})
SUBCODE_UNREACHABLE = 3  # the reference robot's subcode for "target not reachable"
# The MCU reports every 20 ms: one that comes this much before a push is due counts as due.
_PUSH_SLACK_S = 0.005
# A direction this close to the identity's z counts as "no direction given".
_IDENTITY_TOL = 1e-9


@dataclass(frozen=True)
class Out:
    """One message to send."""

    type: str
    device: str
    content: bytes


def status(device: str, code: int, error_name: str = "", message: str = "", sub: int = 0) -> Out:
    return Out("STATUS", device, codec.encode_status(code, error_name, message, sub))


def string(device: str, text: str) -> Out:
    return Out("STRING", device, codec.encode_string(text))


def transform(device: str, matrix_mm: np.ndarray) -> Out:
    return Out("TRANSFORM", device, codec.encode_transform(matrix_mm))


Send = Callable[[list[Out]], None]


@dataclass(frozen=True)
class Peer:
    address: str  # host:port, for the journal
    role: str  # "planner" | "observer" ([igtl] peers)


class Refused(Exception):
    """A request the robot turns down: the STATUS code, its short name and why."""

    def __init__(self, code: int, error_name: str, message: str, sub: int = 0) -> None:
        super().__init__(message)
        self.code, self.error_name, self.message, self.sub = code, error_name, message, sub


@dataclass(frozen=True)
class StateChanged:
    previous: str
    state: str
    cause: str


@dataclass(frozen=True)
class Moved:
    """An MCU report: whether any motor is moving (the position is read from the robot)."""

    moving: bool
    time_s: float


class Robot(Protocol):
    """What the convention needs of the procedure (needled/igtl/procedure_robot.py)."""

    @property
    def state(self) -> str: ...

    @property
    def registered(self) -> bool: ...

    async def stop(self, workphase: str, peer: Peer) -> None: ...

    async def stopped(self) -> None:
        """Return once every shutdown in progress has ended (the MCU holding, or the STOP
        known undeliverable)."""
        ...

    async def register(self, T_scanner_robot_mm: np.ndarray) -> None:
        """Load the registration; ValueError for a matrix that is not a rigid transform."""
        ...

    async def target(
        self, target_mm: np.ndarray, entry_mm: np.ndarray | None
    ) -> tuple[np.ndarray, str]:
        """The planned needle pose (scanner frame) and a message; Refused otherwise."""
        ...

    async def needle_pose(self, T_scanner_needle_mm: np.ndarray, peer: Peer) -> str:
        """Journal a needle pose the scanner measured; what it says of the plan."""
        ...

    def position(self) -> np.ndarray | None:
        """The needle pose now (scanner frame when registered, else robot frame)."""
        ...

    def events(self) -> AsyncIterator[StateChanged | Moved]: ...


def _flags(state: str) -> list[Out]:
    """The reference robot's two flags, as "0"/"1" STRINGs, for a procedure state."""
    return [
        string("IS_IN_TARGETING_POS", "1" if state in AT_TARGET_STATES else "0"),
        string("HAS_REACHED_TARGET", "1" if state == "INSERTED" else "0"),
    ]


class Brp:
    """The convention: messages in, messages out; and what is pushed unasked."""

    def __init__(self, robot: Robot, position_push_hz: float = 10.0) -> None:
        self._robot = robot
        self._push_period_s = 1.0 / position_push_hz
        self.workphase = "UNDEFINED"
        self._retract_pending = False

    # ----------------------------------------------------------------- requests
    async def handle(
        self, mtype: str, device: str, content: bytes, peer: Peer, send: Send
    ) -> list[Out]:
        """The answers to one message. An acknowledgement goes out through ``send`` before
        the request is carried out: a STOP's ACK must not wait for the stop, nor come after
        the state change it causes."""
        prefix, _, ident = device.partition("_")
        if mtype == "STRING" and prefix == "CMD" and ident:
            text = codec.decode_string(content)
            send([string(f"ACK_{ident}", text)])
            return await self._command(text.strip().upper(), peer)
        if mtype == "TRANSFORM" and prefix in ("CLB", "TGT", "NPOS", "NPOSE") and ident:
            matrix = codec.decode_transform(content)
            send([Out("TRANSFORM", f"ACK_{ident}", content)])
            return await self._transform(prefix, matrix, peer)
        if mtype == "STRING" and device in QUERIES:
            return self._query(device)
        if mtype == "STRING" and device == "RETRACT_NEEDLE":
            if peer.role == "observer":
                return [_observer_refusal("RETRACT_NEEDLE", "RETRACT_NEEDLE")]
            return [status("ACK_RETRACT_NEEDLE", codec.STATUS_OK), self._retract()]
        if mtype in GET_TRANSFORM:
            return self._position(flags=False)
        if mtype == "GET_STATUS":
            return self._query("CURRENT_STATUS")
        if mtype == "STATUS":
            return []  # the navigation software's own status: noted by nobody, as the reference
        return [
            status(
                "CURRENT_STATUS",
                codec.STATUS_UNKNOWN_INSTRUCTION,
                "UNKNOWN",
                f"{mtype} {device!r} is not part of the BRP convention",
            )
        ]

    async def _command(self, phase: str, peer: Peer) -> list[Out]:
        if phase not in WORKPHASES:
            return [
                status(
                    "CURRENT_STATUS",
                    codec.STATUS_UNKNOWN_INSTRUCTION,
                    "UNKNOWN_WORKPHASE",
                    f"{phase!r}: workphases are {', '.join(WORKPHASES)}",
                )
            ]
        if peer.role == "observer" and phase not in STOPPING:
            return [_observer_refusal(phase, f"CMD {phase}")]
        if phase in STOPPING:
            await self._robot.stop(phase, peer)
        self.workphase = phase
        entered = status("CURRENT_STATUS", codec.STATUS_OK, phase, f"workphase {phase}")
        out = [entered, self._readiness(phase)]
        if phase == "MOVE_TO_TARGET":
            out += self._position(flags=False)
        return out

    def _readiness(self, phase: str) -> Out:
        """The STATUS named after a workphase just entered, its code the robot's readiness."""
        state = self._robot.state
        ok = status(phase, codec.STATUS_OK, "", state)
        if phase in STOPPING:
            return status(phase, codec.STATUS_OK, "", f"stopped: {state}")
        if phase == "MANUAL":
            return status(
                phase, codec.STATUS_ACCESS_DENIED, "PANEL_ONLY", "manual motion: at the panel only"
            )
        if state in LATCHED_STATES and phase in ("START_UP", "TARGETING", "MOVE_TO_TARGET"):
            return status(
                phase, codec.STATUS_NOT_READY, state, f"{state}: a clinician resets at the panel"
            )
        if phase == "TARGETING":
            if state not in ZEROED_STATES and state not in AT_TARGET_STATES:
                return status(
                    phase,
                    codec.STATUS_ACCESS_DENIED,
                    "NOT_CALIBRATED",
                    f"{state}: the robot is zeroed (calibrated) at the panel first",
                )
            if not self._robot.registered:
                return status(
                    phase,
                    codec.STATUS_ACCESS_DENIED,
                    "NOT_REGISTERED",
                    "no registration: send CLB_<id> in CALIBRATION first",
                )
            if state in NEEDLE_IN_STATES:
                return status(
                    phase, codec.STATUS_NOT_READY, "NEEDLE_IN", f"{state}: a needle is in"
                )
        if phase == "MOVE_TO_TARGET":
            if state in AT_TARGET_STATES:
                return status(phase, codec.STATUS_OK, "", f"{state}: in the targeting position")
            if state == "PLANNED":
                return status(
                    phase,
                    codec.STATUS_NOT_READY,
                    "APPROVAL_REQUIRED",
                    "the clinician approves the move at the needled panel",
                )
            if state == "POSITIONING":
                return status(phase, codec.STATUS_NOT_READY, "MOVING", "moving to the plan")
            return status(
                phase, codec.STATUS_ACCESS_DENIED, "NO_PLAN", f"{state}: send a target first"
            )
        return ok

    async def _transform(self, prefix: str, matrix: np.ndarray, peer: Peer) -> list[Out]:
        reply_name = {"CLB": "CALIBRATION", "TGT": "TARGET"}.get(prefix, self.workphase)
        if peer.role == "observer":
            return [_observer_refusal(reply_name, prefix)]
        robot = self._robot
        try:
            if prefix == "CLB":
                await robot.register(matrix)  # CLB carries T_scanner_robot
                return [status(reply_name, codec.STATUS_OK, "", "registration loaded")]
            if prefix == "TGT":
                target, entry = _target_of(matrix)
                pose, message = await robot.target(target, entry)
                return [
                    status(reply_name, codec.STATUS_OK, "", message),
                    transform("REACHABLE_TARGET", pose),
                ]
            message = await robot.needle_pose(matrix, peer)
            return [status(reply_name, codec.STATUS_OK, "", message)]
        except Refused as exc:
            return [status(reply_name, exc.code, exc.error_name, exc.message, exc.sub)]
        except (ValueError, np.linalg.LinAlgError) as exc:
            return [status(reply_name, codec.STATUS_CONFIG_ERROR, "BAD_TRANSFORM", str(exc))]

    def _query(self, name: str) -> list[Out]:
        state = self._robot.state
        if name == "CURRENT_POSITION":
            return self._position(flags=True)
        if name in ("IS_IN_TARGETING_POS", "HAS_REACHED_TARGET"):
            return [m for m in _flags(state) if m.device == name]
        code = codec.STATUS_PANICK_MODE if state in LATCHED_STATES else codec.STATUS_OK
        return [status(self.workphase, code, state, f"workphase {self.workphase}, {state}")]

    def _position(self, flags: bool) -> list[Out]:
        pose = self._robot.position()
        if pose is None:
            out = [
                status(
                    "CURRENT_POSITION",
                    codec.STATUS_NOT_READY,
                    "NO_POSITION",
                    "needle position unknown until calibrated",
                )
            ]
        else:
            out = [transform("CURRENT_POSITION", pose)]
        if flags:
            out += _flags(self._robot.state)
        return out

    def _retract(self) -> Out:
        state = self._robot.state
        if state in NEEDLE_IN_STATES:
            self._retract_pending = True
            return status(
                "RETRACT_NEEDLE",
                codec.STATUS_NOT_READY,
                "BY_HAND",
                "the needle is withdrawn by hand: the clinician confirms it at the panel",
            )
        return status("RETRACT_NEEDLE", codec.STATUS_OK, "", f"{state}: no needle in the patient")

    # ----------------------------------------------------------------- pushes
    async def pushes(self) -> AsyncIterator[list[Out]]:
        """What every client is told unasked, as it happens."""
        moving, positioning, due_s = False, False, float("-inf")
        async for event in self._robot.events():
            if isinstance(event, StateChanged):
                positioning = event.state == "POSITIONING"
                yield self._on_state(event)
                if event.state in LATCHED_STATES:
                    # STOP / EMERGENCY OK says the robot stopped: not before the shutdown
                    # has (the state latches first, the MCU holds a few ms later; a
                    # navigator told "stopped" in between would see the needle still move).
                    await self._robot.stopped()
                    yield [self._latched_status(event)]
                continue
            # Through the whole move, the camera's checks between its steps included.
            active = event.moving or positioning
            if moving and not event.moving:
                yield self._position(flags=True)  # where the motors stopped
            elif active and event.time_s >= due_s - _PUSH_SLACK_S:
                # On the push clock while reports keep coming (the average rate is the
                # configured one, whatever the reports' jitter); restarted after a pause.
                late = event.time_s - due_s > self._push_period_s
                due_s = (event.time_s if late else due_s) + self._push_period_s
                yield self._position(flags=False)
            moving = event.moving

    def _on_state(self, change: StateChanged) -> list[Out]:
        state = change.state
        code = codec.STATUS_PANICK_MODE if state in LATCHED_STATES else codec.STATUS_OK
        out = [
            status("CURRENT_STATUS", code, state, f"{change.previous} -> {state}: {change.cause}")
        ]
        if state in LATCHED_STATES:
            self.workphase = _latched_phase(state)  # its STATUS: pushes(), once stopped
        elif state == "POSITIONED":
            out.append(status("MOVE_TO_TARGET", codec.STATUS_OK, "", "in the targeting position"))
            out += self._position(flags=True)
        elif state == "INSERTED":
            out.append(string("HAS_REACHED_TARGET", "1"))
        elif state == "RETRACTED" and self._retract_pending:
            self._retract_pending = False
            out.append(status("RETRACT_NEEDLE", codec.STATUS_OK, "", change.cause))
        return out

    def _latched_status(self, change: StateChanged) -> Out:
        return status(_latched_phase(change.state), codec.STATUS_OK, change.state, change.cause)


def _latched_phase(state: str) -> str:
    """The workphase a latched state is told as: STOP for ESTOP, EMERGENCY for FAULT."""
    return "STOP" if state == "ESTOP" else "EMERGENCY"


def _target_of(T: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """A TGT pose's target, and an entry 50 mm back along its z axis unless the rotation is
    the identity (the robot chooses the line)."""
    target = T[:3, 3]
    if np.allclose(T[:3, :3], np.eye(3), atol=_IDENTITY_TOL):
        return target, None
    z = T[:3, 2]
    norm = float(np.linalg.norm(z))
    if norm < 1e-6:
        raise ValueError("the target pose's z axis is zero")
    return target, target - 50.0 * z / norm


def _observer_refusal(reply_name: str, what: str) -> Out:
    return status(
        reply_name,
        codec.STATUS_ACCESS_DENIED,
        "OBSERVER",
        f"{what}: this peer's role is observer ([igtl] peers): queries and STOP only",
    )
