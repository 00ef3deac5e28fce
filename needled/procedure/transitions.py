"""The procedure's states and the one transition table every guard derives from.

The table is data: the API's 409 messages, the clinician panel's enabled buttons and the docs
(``needled.procedure.transitions.table_json()``) all read it, so they cannot disagree with
the code.

Safety rules encoded here:
- FAULT and ESTOP are reachable from every state and latch: only ``reset`` by a clinician leaves
  them, and it lands in READY only when the position is still known, else in UNCALIBRATED.
- Any loss of position (MCU reset, lost steps beyond tolerance, link loss during motion) sends
  the robot to UNCALIBRATED (``position_lost``), whatever it was doing.
- Motion triggers (calibrate, approve) come only from states where no needle is in the patient.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

Role = Literal["planner", "clinician", "service"]


class State(StrEnum):
    UNCALIBRATED = "UNCALIBRATED"
    CALIBRATING = "CALIBRATING"
    READY = "READY"
    IDENTIFYING = "IDENTIFYING"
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
MOVING = frozenset({State.CALIBRATING, State.IDENTIFYING, State.POSITIONING})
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
_SERVICE = frozenset({"service"})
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
        "identify",
        frozenset({State.READY}),
        State.IDENTIFYING,
        _SERVICE,
        "identification sweep of every channel under the camera (moves the robot; service)",
    ),
    Transition(
        "identification_done",
        frozenset({State.IDENTIFYING}),
        State.READY,
        _INTERNAL,
        "sweep back at zero; the identified model is saved (used from the next start)",
    ),
    Transition(
        "identification_failed",
        frozenset({State.IDENTIFYING}),
        State.READY,
        _INTERNAL,
        "sweep or fit failed; the robot holds where it stopped, its position still known",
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
        "release_needle",
        frozenset({State.INSERTED}),
        State.READY,
        _CLIN,
        "the guides let go of the inserted needle: it stays in the patient, an obstacle to "
        "every later plan and move (multi-electrode)",
    ),
    Transition(
        "release_needle_uncalibrated",
        frozenset({State.INSERTED}),
        State.UNCALIBRATED,
        _CLIN,
        "the needle let go of as above; the zero was lost meanwhile",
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
