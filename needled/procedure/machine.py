"""The procedure's state at run time: :class:`ProcedureMachine` fires the transitions of the
table in needled/procedure/transitions.py, journals and publishes every change, and keeps the
latch's reason and what a restart recovered."""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from typing import Any, Literal

from needled.events import EventBus, Topic
from needled.journal import Journal
from needled.procedure.transitions import (
    ALL,
    LATCHED,
    MOVING,
    NEEDLE_IN,
    TABLE,
    Role,
    State,
    Transition,
    allowed_triggers,
    table_json,
    transition,
)

log = logging.getLogger(__name__)

__all__ = [
    "ALL",
    "LATCHED",
    "MOVING",
    "NEEDLE_IN",
    "STATE_TOPIC",
    "TABLE",
    "ProcedureMachine",
    "Role",
    "State",
    "StateChange",
    "Transition",
    "WrongState",
    "allowed_triggers",
    "table_json",
    "transition",
]


# --------------------------------------------------------------------------- runtime


@dataclass(frozen=True)
class StateChange:
    """One transition, as journaled and published on ``procedure.state``."""

    previous: str
    state: str
    trigger: str
    cause: str
    actor: str
    time_unix_s: float


STATE_TOPIC = Topic("procedure.state", StateChange)

# After these the robot holds no needle in the patient: withdrawn, or let go of there (the
# electrodes left in are obstacles, kept apart: needled/procedure/electrodes.py).
NEEDLE_FREED = frozenset(
    {
        "retraction_done",
        "retraction_done_uncalibrated",
        "release_needle",
        "release_needle_uncalibrated",
    }
)


class WrongState(Exception):
    """A request that the current state does not allow (the API answers 409)."""

    def __init__(self, state: State, trigger: str, latched: str | None = None) -> None:
        """``latched``: the cause of a latched state, said with it (a planning system told
        only "FAULT" cannot tell its operator what to fix)."""
        self.state = state
        self.trigger = trigger
        allowed = [t for t in allowed_triggers(state) if transition(t).roles]
        why = f" ({latched})" if latched else ""
        super().__init__(
            f"cannot {trigger} in state {state.value}{why}; "
            f"allowed here: {', '.join(allowed) or 'none'}"
        )


class ProcedureMachine:
    """Holds the procedure state; every change is journaled and published.

    Normal transitions are journaled (fsynced) *before* they take effect, so an acknowledged
    change is never lost. ``estop`` and ``fault`` take effect at once, synchronously, and are
    journaled right after: stopping must never wait for a disk.
    """

    def __init__(self, journal: Journal, bus: EventBus) -> None:
        self._journal = journal
        self._bus = bus
        self.state = State.UNCALIBRATED
        self.position_known = False
        # A needle may be in the patient from the start of an insertion until the clinician
        # confirms it is out; no reset or fault path may lead to motion meanwhile.
        self.needle_in = False
        self.latched_reason: str | None = None
        # Set at start when the journal shows the last run ended with the procedure under
        # way: what state it was in, whether the stop was clean, what that means now.
        self.recovery: dict[str, Any] | None = None
        self._lock = asyncio.Lock()
        self._pending: set[asyncio.Task[Any]] = set()
        self.journal_errors = 0

    def can(self, trigger: str) -> bool:
        return self.state in transition(trigger).sources

    def _apply(self, t: Transition, cause: str, actor: str) -> StateChange:
        change = StateChange(self.state.value, t.target.value, t.trigger, cause, actor, time.time())
        self.state = t.target
        # The reason shows only while latched: READY after a reset names no old STOP.
        self.latched_reason = cause if t.target in LATCHED else None
        if t.target == State.UNCALIBRATED:
            self.position_known = False
        elif t.trigger == "calibration_done":
            self.position_known = True
        if t.target == State.INSERTING:
            self.needle_in = True
        elif t.trigger in NEEDLE_FREED:
            self.needle_in = False
            self.recovery = None
        self._bus.publish(STATE_TOPIC, change)
        return change

    async def fire(self, trigger: str, cause: str, actor: str = "daemon") -> StateChange:
        """Apply ``trigger`` if the current state allows it, else raise ``WrongState``."""
        t = transition(trigger)
        if trigger == "estop":
            return await self.latch("estop", cause, actor)
        if trigger == "fault":
            return await self.latch("fault", cause, actor)
        async with self._lock:
            if self.state not in t.sources:
                raise self.refuse(trigger)
            before = self.state
            try:
                await self._journal.append(
                    "procedure.transition", self._record(before, t, trigger, cause, actor)
                )
            except asyncio.CancelledError:
                # The caller was ended (a shutdown cancels the procedure's task) while the
                # record was being written: it never takes effect, and the journal says so.
                self._write_later("procedure.superseded", {"trigger": trigger, "by": "cancelled"})
                raise
            if self.state != before:
                # An estop/fault landed while the disk was busy: it wins, and the journal
                # says the transition just written never took effect.
                await self._journal.append(
                    "procedure.superseded", {"trigger": trigger, "by_state": self.state.value}
                )
                raise self.refuse(trigger)
            return self._apply(t, cause, actor)

    def refuse(self, trigger: str) -> WrongState:
        """The refusal of ``trigger`` in the current state, a latched state's cause with it."""
        return WrongState(
            self.state, trigger, self.latched_reason if self.state in LATCHED else None
        )

    def latch_now(self, trigger: Literal["estop", "fault"], cause: str, actor: str) -> StateChange:
        """Synchronous ESTOP/FAULT, callable from any callback; journaling follows."""
        t = transition(trigger)
        if self.state == State.FAULT and trigger == "fault":
            return StateChange(
                self.state.value, self.state.value, trigger, cause, actor, time.time()
            )
        before = self.state
        change = self._apply(t, cause, actor)
        self._write_later("procedure.transition", self._record(before, t, trigger, cause, actor))
        return change

    def _record(
        self, before: State, t: Transition, trigger: str, cause: str, actor: str
    ) -> dict[str, Any]:
        """A transition's journal record. ``needle_in`` is what it will be after the
        transition: a restart reads it from the last record alone."""
        if t.target == State.INSERTING:
            needle_in = True
        elif trigger in NEEDLE_FREED:
            needle_in = False
        else:
            needle_in = self.needle_in
        return {
            "from": before.value,
            "to": t.target.value,
            "trigger": trigger,
            "cause": cause,
            "actor": actor,
            "needle_in": needle_in,
        }

    def _write_later(self, kind: str, payload: dict[str, Any]) -> None:
        """Journal without waiting (latches must not wait on a disk); ``flush`` awaits it."""
        task = asyncio.get_running_loop().create_task(self._journal.append(kind, payload))
        self._pending.add(task)
        task.add_done_callback(self._pending.discard)

    async def latch(
        self, trigger: Literal["estop", "fault"], cause: str, actor: str
    ) -> StateChange:
        change = self.latch_now(trigger, cause, actor)
        await self.flush()
        return change

    async def flush(self) -> None:
        """Wait until every latched change has reached the journal. A failed write is
        logged and counted, never raised: the latch itself has already happened."""
        if self._pending:
            for result in await asyncio.gather(*self._pending, return_exceptions=True):
                if isinstance(result, Exception):
                    self.journal_errors += 1
                    log.error("latched transition not journaled", extra={"reason": repr(result)})

    async def lose_position(self, cause: str) -> None:
        """The zero is gone (MCU reset, step loss, link loss): recalibration is required.

        In FAULT/ESTOP the state stays latched, but the later reset lands in UNCALIBRATED.
        """
        self.position_known = False
        if self.can("position_lost"):
            await self.fire("position_lost", cause)

    def refine_latched_reason(self, was: str, now: str) -> None:
        """Replace the latched reason ``was`` by the fuller ``now`` (a STOP that latched
        before reading what its caller said); another latch meanwhile keeps its own."""
        if self.state in LATCHED and self.latched_reason == was:
            self.latched_reason = now

    async def recover(self, last: dict[str, Any] | None, clean: bool) -> None:
        """At start, from the journal's last transition (``last``, its payload) and whether
        the last run stopped cleanly: RETRACTED if a needle may be in the patient (nothing
        moves until the clinician confirms it is out), else UNCALIBRATED (the zero of a
        stopped robot is never trusted)."""
        if last is None:
            return  # a new journal: nothing was under way
        was = str(last.get("to", "UNCALIBRATED"))
        if "needle_in" in last:
            needle = bool(last["needle_in"])
        else:  # a journal from before the field: judge by the states, erring to "in"
            risky = {s.value for s in NEEDLE_IN | {State.RETRACTED}}
            needle = was in risky or (
                was in {s.value for s in LATCHED} and last.get("from") in risky
            )
        how = "a clean stop" if clean else "an unclean stop"
        if not needle and was == State.UNCALIBRATED.value and clean:
            return
        if needle:
            note = (
                f"recovered after {how} while {was}: a needle may be in the patient; the "
                "robot stays still until the clinician confirms it is out"
            )
        else:
            note = f"recovered after {how} while {was}: the zero is unknown, calibrate again"
        self.recovery = {"previous_state": was, "clean_stop": clean, "note": note}
        if needle:
            self.needle_in = True
            await self.fire("recover_retracted", note, "daemon")
        else:
            await self._journal.append("procedure.recovered", dict(self.recovery))

    async def reset(self, actor: str) -> StateChange:
        """Leave FAULT/ESTOP: RETRACTED while a needle may be in (the clinician confirms it
        is out before anything can move), else READY if the zero is known, else
        UNCALIBRATED."""
        if self.needle_in:
            trigger = "reset_retracted"
        else:
            trigger = "reset_ready" if self.position_known else "reset_uncalibrated"
        if self.state not in LATCHED:
            raise self.refuse("reset")
        return await self.fire(trigger, f"reset by {actor}", actor)
