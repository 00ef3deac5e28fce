"""What the motion controller answers: a move's result, its status snapshot, and why a move
was refused or ended early (re-exported by :mod:`needled.motion.controller`)."""

from __future__ import annotations

from dataclasses import dataclass


class MotionError(Exception):
    """A move was refused or did not complete; ``reason`` says why."""


class MoveStopped(MotionError):
    """The move ended early by STOP (the robot holds where it stopped)."""


class MotionLatched(MoveStopped):
    """Refused: the shutdown path has latched motion; only :meth:`reset_fault` clears it."""


@dataclass(frozen=True)
class MoveResult:
    commanded_steps: dict[int, int]
    reported_steps: dict[int, int]
    duration_s: float


@dataclass(frozen=True)
class MotionStatus:
    """Snapshot for the API/view: what was commanded vs what the MCU reports."""

    connected: bool
    moving: bool
    calibrated: bool
    position_lost: bool
    fault: str | None
    halted: str | None
    commanded_steps: dict[int, int]
    reported_steps: dict[int, int] | None
    mcu_faults: tuple[str, ...]
