"""The procedure's states and the one transition table every guard derives from.

The table is data: the API's 409 messages, the clinician panel's enabled buttons and the docs
(``needled.procedure.machine.table_json()``) all read it, so they cannot disagree with the code.

Safety rules encoded here:
- FAULT and ESTOP are reachable from every state and latch: only ``reset`` by a clinician leaves
  them, and it lands in READY only when the position is still known, else in UNCALIBRATED.
- Any loss of position (MCU reset, lost steps beyond tolerance, link loss during motion) sends
  the robot to UNCALIBRATED (``position_lost``), whatever it was doing.
- Motion triggers (calibrate, approve) come only from states where no needle is in the patient.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Literal

from needled.events import EventBus, Topic
from needled.journal import Journal

Role = Literal["planner", "clinician", "service"]

log = logging.getLogger(__name__)


class State(StrEnum):
    UNCALIBRATED = "UNCALIBRATED"
    CALIBRATING = "CALIBRATING"
    READY = "READY"
    PLANNED = "PLANNED"
    POSITIONING = "POSITIONING"
    POSITIONED = "POSITIONED"
    INSERTING = "INSERTING"
    INSERTED = "INSERTED"
    RETRACTED = "RETRACTED"
    FAULT = "FAULT"
    ESTOP = "ESTOP"


ALL = frozenset(State)
LATCHED = frozenset({State.FAULT, State.ESTOP})
# States in which the robot may be commanded to move (calibration or positioning).
MOVING = frozenset({State.CALIBRATING, State.POSITIONING})
# States with a needle (possibly) in the patient: nothing may move the robot there.
NEEDLE_IN = frozenset({State.INSERTING, State.INSERTED})


@dataclass(frozen=True)
class Transition:
    trigger: str
    sources: frozenset[State]
    target: State
    # Roles that may fire it from the API; empty = internal only (fired by the daemon itself).
    roles: frozenset[str]
    doc: str


_CLIN = frozenset({"clinician", "service"})
_PLAN = frozenset({"planner", "clinician", "service"})
_ANY = frozenset({"planner", "clinician", "service"})
_INTERNAL: frozenset[str] = frozenset()

TABLE: tuple[Transition, ...] = (
    Transition(
        "calibrate",
        frozenset({State.UNCALIBRATED, State.READY}),
        State.CALIBRATING,
        _CLIN,
        "start vision-guided zeroing (moves the robot)",
    ),
    Transition(
        "calibration_done",
        frozenset({State.CALIBRATING}),
        State.READY,
        _INTERNAL,
        "zeroing verified; firmware zero set",
    ),
    Transition(
        "calibration_failed",
        frozenset({State.CALIBRATING}),
        State.UNCALIBRATED,
        _INTERNAL,
        "zeroing failed; nothing left moving",
    ),
    Transition(
        "plan",
        frozenset({State.READY, State.PLANNED, State.POSITIONED}),
        State.PLANNED,
        _PLAN,
        "a reachable plan for a target (replaces any earlier plan)",
    ),
    Transition("cancel_plan", frozenset({State.PLANNED}), State.READY, _PLAN, "drop the plan"),
    Transition(
        "approve",
        frozenset({State.PLANNED}),
        State.POSITIONING,
        _CLIN,
        "clinician approves the plan: the robot moves",
    ),
    Transition(
        "positioning_done",
        frozenset({State.POSITIONING}),
        State.POSITIONED,
        _INTERNAL,
        "measured pose within tolerance",
    ),
    Transition(
        "positioning_stopped",
        frozenset({State.POSITIONING}),
        State.READY,
        _INTERNAL,
        "move ended short of the plan with position known",
    ),
    Transition(
        "insert",
        frozenset({State.POSITIONED}),
        State.INSERTING,
        _CLIN,
        "clinician starts the manual insertion",
    ),
    Transition(
        "insertion_complete",
        frozenset({State.INSERTING}),
        State.INSERTED,
        _CLIN,
        "clinician confirms the needle is at depth",
    ),
    Transition(
        "retract",
        frozenset({State.INSERTING, State.INSERTED}),
        State.RETRACTED,
        _CLIN,
        "clinician withdraws the needle",
    ),
    Transition(
        "retraction_done",
        frozenset({State.RETRACTED}),
        State.READY,
        _CLIN,
        "needle out of the patient; robot free to move again",
    ),
    Transition(
        "fault", ALL - {State.FAULT}, State.FAULT, _INTERNAL, "a safety monitor or component failed"
    ),
    Transition(
        "estop",
        ALL,
        State.ESTOP,
        _ANY,
        "STOP: all motion halts and holds; accepted from any valid token",
    ),
    Transition(
        "position_lost",
        # Not with a needle in: that would land in UNCALIBRATED, where calibration moves the
        # robot. The zero is marked lost and the retraction ends in UNCALIBRATED instead.
        ALL - LATCHED - NEEDLE_IN - {State.UNCALIBRATED, State.RETRACTED},
        State.UNCALIBRATED,
        _INTERNAL,
        "MCU reset, step loss or link loss: the zero is no longer known",
    ),
    Transition(
        "reset_ready",
        LATCHED,
        State.READY,
        _INTERNAL,
        "reset by a clinician with the position still known",
    ),
    Transition(
        "reset_retracted",
        LATCHED,
        State.RETRACTED,
        _INTERNAL,
        "reset by a clinician while a needle may be in the patient: confirm it is out first",
    ),
    Transition(
        "retraction_done_uncalibrated",
        frozenset({State.RETRACTED}),
        State.UNCALIBRATED,
        _CLIN,
        "needle out of the patient; the zero was lost meanwhile, so recalibrate",
    ),
    Transition(
        "recover_retracted",
        frozenset({State.UNCALIBRATED}),
        State.RETRACTED,
        _INTERNAL,
        "start after a stop while a needle may have been in the patient: confirm it is out",
    ),
    Transition(
        "reset_uncalibrated",
        LATCHED,
        State.UNCALIBRATED,
        _INTERNAL,
        "reset by a clinician after the position was lost",
    ),
)

_BY_TRIGGER: dict[str, Transition] = {t.trigger: t for t in TABLE}
assert len(_BY_TRIGGER) == len(TABLE), "duplicate trigger in the transition table"


def transition(trigger: str) -> Transition:
    try:
        return _BY_TRIGGER[trigger]
    except KeyError:
        raise KeyError(f"unknown trigger {trigger!r}") from None


def allowed_triggers(state: State) -> list[str]:
    return [t.trigger for t in TABLE if state in t.sources]


def table_json() -> str:
    """The transition table as JSON, for the docs and the clinician panel."""
    return json.dumps(
        {
            "states": [s.value for s in State],
            "transitions": [
                {
                    "trigger": t.trigger,
                    "from": sorted(s.value for s in t.sources),
                    "to": t.target.value,
                    "roles": sorted(t.roles),
                    "doc": t.doc,
                }
                for t in TABLE
            ],
        },
        indent=2,
    )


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


class WrongState(Exception):
    """A request that the current state does not allow (the API answers 409)."""

    def __init__(self, state: State, trigger: str) -> None:
        self.state = state
        self.trigger = trigger
        allowed = [t for t in allowed_triggers(state) if transition(t).roles]
        super().__init__(
            f"cannot {trigger} in state {state.value}; allowed here: {', '.join(allowed) or 'none'}"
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
        elif t.trigger in ("retraction_done", "retraction_done_uncalibrated"):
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
                raise WrongState(self.state, trigger)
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
                raise WrongState(self.state, trigger)
            return self._apply(t, cause, actor)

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
        elif trigger in ("retraction_done", "retraction_done_uncalibrated"):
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
            raise WrongState(self.state, "reset")
        return await self.fire(trigger, f"reset by {actor}", actor)
