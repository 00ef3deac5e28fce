"""Supervision of the daemon's background tasks.

Every background task is created here, kept in a set and watched: a task that raises, or that
returns while it was meant to run for the daemon's lifetime, is reported to ``on_fault`` with its
name and the reason. Nothing is fire-and-forget, so nothing dies silently.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Coroutine
from typing import Any

log = logging.getLogger(__name__)

FaultHandler = Callable[[str, str], None]


class Supervisor:
    def __init__(self, on_fault: FaultHandler) -> None:
        self._on_fault = on_fault
        self._tasks: dict[asyncio.Task[Any], bool] = {}
        self._stopping = False

    def spawn(
        self, name: str, coro: Coroutine[Any, Any, Any], *, forever: bool = True
    ) -> asyncio.Task[Any]:
        """Run ``coro`` as a supervised task. ``forever``: returning early is a fault too."""
        if self._stopping:
            coro.close()
            raise RuntimeError(f"cannot start task {name!r}: daemon is stopping")
        task = asyncio.get_running_loop().create_task(coro, name=name)
        self._tasks[task] = forever
        task.add_done_callback(self._done)
        return task

    def _done(self, task: asyncio.Task[Any]) -> None:
        forever = self._tasks.pop(task, None)
        if forever is None or task.cancelled() or self._stopping:
            # None: retired by its owner before it ended (an orderly component stop).
            return
        exc = task.exception()
        if exc is not None:
            reason = f"{type(exc).__name__}: {exc}"
            log.error(
                "task crashed", extra={"task": task.get_name(), "reason": reason}, exc_info=exc
            )
            self._on_fault(task.get_name(), reason)
        elif forever:
            self._on_fault(task.get_name(), "task exited unexpectedly")

    def retire(self, task: asyncio.Task[Any]) -> None:
        """Stop watching ``task``: its owner is about to end it on purpose."""
        self._tasks.pop(task, None)

    @property
    def running(self) -> list[str]:
        return sorted(t.get_name() for t in self._tasks)

    async def stop(self, timeout_s: float) -> None:
        """Cancel every task and wait for them, at most ``timeout_s``."""
        self._stopping = True
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        if tasks:
            _, pending = await asyncio.wait(tasks, timeout=timeout_s)
            for task in pending:
                log.warning("task did not stop in time", extra={"task": task.get_name()})
        self._tasks.clear()
