"""The one shutdown path: every ESTOP and every FAULT, whatever its source, ends here.

Klipper's ``invoke_shutdown`` habit: many sources (REST STOP, the panel, the 3D view's button,
OpenIGTLink STOP, the e-stop input, the safety monitors, a motion fault, a failed supervised
task, a journal failure), one function, always the same order:

1. latch the procedure state (ESTOP or FAULT): from this line no request can start a move;
2. latch the motion controller: it refuses every MOVE and SET_ZERO until an explicit reset,
   whoever asks, so a task that has not yet noticed cannot move the robot;
3. send STOP to every channel;
4. cancel the procedure's running task (calibration, positioning) and wait for it to end;
5. journal the shutdown with its cause.

Steps 1 and 2 are synchronous, so :meth:`ShutdownPath.trip` can be called from any callback
(a task's done-callback, a thread's hand-over); nothing before the journal waits on a disk.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Literal, Protocol

from needled.journal import Journal
from needled.procedure.machine import ProcedureMachine

log = logging.getLogger(__name__)

Kind = Literal["estop", "fault"]


class MotionLatch(Protocol):
    """What the shutdown path needs of motion: a synchronous latch and a STOP that never
    raises (an undeliverable STOP is logged; the MCU's watchdog stops it within 500 ms)."""

    def latch(self, cause: str) -> None: ...

    async def halt(self, cause: str) -> None: ...


@dataclass(frozen=True)
class Trip:
    """One call of the shutdown path, as journaled (``shutdown`` records)."""

    kind: Kind
    cause: str
    source: str
    actor: str
    position_lost: bool
    time_unix_s: float
    # Where it came from, for the journal: interface, peer address, token role, ...
    details: dict[str, Any] = field(default_factory=dict)


class ShutdownPath:
    def __init__(
        self,
        machine: ProcedureMachine,
        journal: Journal,
        motion: MotionLatch,
        end_task: Callable[[], Awaitable[None]],
    ) -> None:
        self._machine = machine
        self._journal = journal
        self._motion = motion
        self._end_task = end_task
        self._running: set[asyncio.Task[None]] = set()
        self.trips = 0
        self.last: Trip | None = None
        self.journal_errors = 0

    def trip(
        self,
        kind: Kind,
        reason: str,
        source: str,
        actor: str | None = None,
        *,
        position_lost: bool = False,
        details: dict[str, Any] | None = None,
    ) -> asyncio.Task[None]:
        """Latch now (steps 1 and 2); the returned task sends STOP, ends the running task
        and journals (steps 3 to 5). Callable from any callback on the loop."""
        cause = reason if reason.startswith(f"{source}: ") else f"{source}: {reason}"
        trip = Trip(
            kind, cause, source, actor or source, position_lost, time.time(), dict(details or {})
        )
        self.trips += 1
        self.last = trip
        self._machine.latch_now(kind, cause, trip.actor)  # 1
        if position_lost:
            # Latched already, so this only marks the zero lost: the reset lands UNCALIBRATED.
            self._machine.position_known = False
        self._motion.latch(cause)  # 2
        # A STOP is an operator's action (a warning); a FAULT is something that went wrong.
        log.log(
            logging.WARNING if kind == "estop" else logging.ERROR,
            # The cause in the message too: a test's captured log shows only the message.
            "shutdown (%s): %s",
            kind,
            cause,
            extra={"kind": kind, "cause": cause, "actor": trip.actor},
        )
        task = asyncio.get_running_loop().create_task(self._finish(trip), name=f"shutdown.{kind}")
        self._running.add(task)
        task.add_done_callback(self._done)
        return task

    def _done(self, task: asyncio.Task[None]) -> None:
        self._running.discard(task)
        if not task.cancelled() and task.exception() is not None:
            # Nobody may be awaiting a trip from a callback: never let its failure vanish.
            log.error("shutdown step failed", extra={"reason": repr(task.exception())})

    async def __call__(
        self,
        kind: Kind,
        reason: str,
        source: str,
        actor: str | None = None,
        *,
        position_lost: bool = False,
        details: dict[str, Any] | None = None,
    ) -> None:
        """Trip and wait until the robot is stopped, the task ended and the record written.
        Shielded: a caller cancelled meanwhile (its own task being ended by this very
        shutdown) does not cut the shutdown short."""
        task = self.trip(kind, reason, source, actor, position_lost=position_lost, details=details)
        await asyncio.shield(task)

    async def settled(self) -> None:
        """Wait for every shutdown in progress (a reset must not race the task's end)."""
        while self._running:
            await asyncio.gather(*list(self._running), return_exceptions=True)

    async def _finish(self, trip: Trip) -> None:
        try:
            await self._motion.halt(trip.cause)  # 3
        finally:
            await self._end_task()  # 4
            await self._machine.flush()
            try:  # 5
                await self._journal.append("shutdown", asdict(trip))
            except Exception as exc:  # the latch and the STOP have happened; say so, go on
                self.journal_errors += 1
                log.error("shutdown not journaled", extra={"reason": repr(exc)})
