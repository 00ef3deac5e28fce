"""The one procedure task that may move the robot (a calibration or a positioning), and the
tickets that keep a stale task's result from being applied.

A ticket holds the epoch the task started in (every trip and every new task bumps it), the
state it started from and the plan it serves; its result, journal records and transitions
apply only while all three still hold.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any

from needled.procedure.machine import ProcedureMachine, State, WrongState
from needled.supervisor import Supervisor

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Ticket:
    """What a procedure task was started for: its result applies only while all holds."""

    epoch: int
    state: State
    plan_id: str | None


class TaskSlot:
    def __init__(
        self,
        machine: ProcedureMachine,
        plan_id: Callable[[], str | None],
        supervisor: Supervisor,
        end_timeout_s: float,
    ) -> None:
        self._machine = machine
        self._plan_id = plan_id
        self._supervisor = supervisor
        self._end_timeout_s = end_timeout_s
        self._epoch = 0
        self._task: asyncio.Task[Any] | None = None

    @property
    def running(self) -> str | None:
        """The running task's name, or None."""
        task = self._task
        return task.get_name() if task is not None and not task.done() else None

    def invalidate(self) -> None:
        """A trip: every ticket issued so far is stale, even one whose task outlives its
        cancellation (synchronous: the shutdown path's latch step calls it)."""
        self._epoch += 1

    def ticket(self) -> Ticket:
        self._epoch += 1
        return Ticket(self._epoch, self._machine.state, self._plan_id())

    def still_current(self, ticket: Ticket) -> bool:
        """No trip, no other task since ``ticket``; same state, same plan."""
        return (
            ticket.epoch == self._epoch
            and self._machine.state == ticket.state
            and self._plan_id() == ticket.plan_id
        )

    async def fire_if_current(self, ticket: Ticket, trigger: str, cause: str) -> None:
        """A task's outcome, applied only while the task is current. A latch landing while
        the transition is being journaled supersedes it (the machine journals that): the
        task just ends, it has not failed."""
        if not self.still_current(ticket):
            return
        try:
            await self._machine.fire(trigger, cause)
        except WrongState:
            if self.still_current(ticket):
                raise

    async def spawn(self, name: str, coro: Coroutine[Any, Any, None]) -> None:
        # Never two: a task left over (it should not be) is ended before the next starts.
        await self.end()
        self._task = self._supervisor.spawn(name, coro, forever=False)

    async def end(self) -> None:
        """Cancel the running procedure task and wait (bounded) until it has ended."""
        task = self._task
        if task is None or task.done() or task is asyncio.current_task():
            return
        task.cancel()
        _, pending = await asyncio.wait({task}, timeout=self._end_timeout_s)
        if pending:
            # Motion is latched, so it cannot move the robot; say that it hangs.
            log.error("procedure task did not end", extra={"task": task.get_name()})
