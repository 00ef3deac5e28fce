"""Real-time scheduling for the control loop, as the cart's unit grants it.

The daemon's threads (event loop, vision, kinematics) run under SCHED_RR at
``[daemon] realtime_priority`` so that other work on the PC (a browser, a busy process,
the simulator) cannot delay a STOP, a heartbeat or a safety check by a scheduler slice:
with two busy loops on this machine's 2 cores the loop's lag p99 went from ~12 ms at
normal priority to ~1 ms. The kernel's RT throttling (95 % of each second) still leaves
the rest of the machine alive if the daemon ever spins.

Only the calling thread and the threads it creates afterwards are affected; the daemon
calls :func:`enter` from its loop thread before it starts anything, and child processes
that are not part of the control loop reset themselves (the simulator does).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Previous:
    policy: int
    priority: int


def enter(
    priority: int, what: str = "control loop", setting: str = "[daemon] realtime_priority"
) -> Previous | None:
    """Switch this thread to SCHED_RR at ``priority`` (0: leave it as it is). Returns what
    to restore, or None when nothing changed (off, unsupported, or not permitted).
    ``what`` and ``setting`` name the thread and its config key in the log."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return None
    before = Previous(os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(priority))
    except PermissionError:
        log.warning(
            f"real-time scheduling not permitted: the {what} runs at normal priority "
            f"(grant CAP_SYS_NICE or LimitRTPRIO, or set {setting} = 0)",
            extra={"priority": priority},
        )
        return None
    log.info(f"{what} scheduled SCHED_RR", extra={"priority": priority})
    return before


def leave(previous: Previous | None) -> None:
    """Restore the scheduling :func:`enter` replaced."""
    if previous is not None:
        os.sched_setscheduler(0, previous.policy, os.sched_param(previous.priority))


def reset_to_normal() -> None:
    """For a child process that is not part of the control loop (the simulator, which then
    raises its MCU clock alone: see needled.sim.world)."""
    if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
