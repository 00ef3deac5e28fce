"""Safety monitors, all ending in one ``shutdown(reason)``.

Each monitor is a small object that looks at one thing (serial link, camera freshness, following
error, loop lag) and returns a reason when it is unsafe to go on. The ``SafetyMonitors`` polls
them at a fixed rate on the event loop and hands a trip to the daemon's one shutdown path
(:mod:`needled.procedure.shutdown`: latch FAULT, latch motion, STOP, end the running task,
journal). Klipper's habit: many small checks, one shutdown.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass
from typing import Protocol

from needled.lagprobe import LoopLagProbe
from needled.procedure.machine import MOVING, ProcedureMachine, State

log = logging.getLogger(__name__)

# The shutdown path, as the monitors use it: (reason, source, position_lost).
Shutdown = Callable[[str, str, bool], Awaitable[None]]


class Monitor(Protocol):
    name: str
    # States in which the monitor applies; a camera going stale matters only while moving.
    active_in: frozenset[State]
    # Whether a trip also means the step counts no longer say where the robot is.
    position_lost: bool

    def check(self, now_s: float) -> str | None:
        """A reason to shut down now, or None while all is well."""


@dataclass
class LoopLagMonitor:
    """A stalled event loop delays STOP and heartbeats: shut down if lag passes a limit."""

    probe: LoopLagProbe
    limit_ms: float
    name: str = "loop_lag"
    active_in: frozenset[State] = MOVING
    position_lost: bool = False

    def check(self, now_s: float) -> str | None:
        last = self.probe.last_ms
        if last > self.limit_ms:
            return f"event-loop lag {last:.1f} ms exceeds {self.limit_ms:.1f} ms during motion"
        return None


@dataclass
class FreshnessMonitor:
    """Something that must keep arriving (camera frames, MCU state reports) went quiet."""

    name: str
    last_seen_s: Callable[[], float | None]
    max_age_ms: float
    what: str
    active_in: frozenset[State] = MOVING
    position_lost: bool = False

    def check(self, now_s: float) -> str | None:
        seen = self.last_seen_s()
        if seen is None:
            return f"no {self.what} received"
        age_ms = (now_s - seen) * 1000.0
        if age_ms > self.max_age_ms:
            return f"{self.what} is {age_ms:.0f} ms old (limit {self.max_age_ms:.0f} ms)"
        return None


@dataclass
class ThresholdMonitor:
    """A measured quantity (e.g. following error in steps) above its limit."""

    name: str
    value: Callable[[], float | None]
    limit: float
    what: str
    unit: str
    active_in: frozenset[State] = MOVING
    position_lost: bool = False
    # Where the value came from, said beside a trip (which joint, what each side read): a
    # number alone does not tell a stalled motor from a misread marker.
    detail: Callable[[], str] | None = None

    def check(self, now_s: float) -> str | None:
        v = self.value()
        if v is not None and v > self.limit:
            why = f"{self.what} {v:.3f} {self.unit} exceeds {self.limit:.3f} {self.unit}"
            return f"{why} ({self.detail()})" if self.detail is not None else why
        return None


class SafetyMonitors:
    name = "safety"

    def __init__(
        self,
        procedure: ProcedureMachine,
        shutdown: Shutdown,
        monitors: Iterable[Monitor] = (),
        period_ms: float = 20.0,
    ) -> None:
        self._procedure = procedure
        self._shutdown = shutdown
        self.monitors: list[Monitor] = list(monitors)
        self.period_s = period_ms / 1000.0
        self.shutdowns = 0
        self.last_reason: str | None = None

    async def shutdown(
        self, reason: str, source: str = "safety", position_lost: bool = False
    ) -> None:
        """Trip the shutdown path. With ``position_lost`` the later reset lands in
        UNCALIBRATED."""
        self.shutdowns += 1
        self.last_reason = f"{source}: {reason}"
        await self._shutdown(reason, source, position_lost)

    def check_once(self, now_s: float) -> tuple[Monitor, str] | None:
        state = self._procedure.state
        for monitor in self.monitors:
            if state in monitor.active_in:
                reason = monitor.check(now_s)
                if reason is not None:
                    return monitor, reason
        return None

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            tripped = self.check_once(loop.time())
            if tripped is not None:
                monitor, reason = tripped
                await self.shutdown(reason, monitor.name, monitor.position_lost)
            await asyncio.sleep(self.period_s)
