"""What a moving state is doing now, for the clinician: its stage in words and the move
under way with how long it takes, published on ``procedure.progress`` (the panel counts the
move down) and held for the procedure's view.

A move's duration is exact, not a guess: the MCU steps every channel at a constant rate,
scaled so all finish together, so the longest channel's travel over the rate is when it
ends (a STOP or a fault ends it sooner; the next state change says so)."""

from __future__ import annotations

import time
from dataclasses import dataclass

from needled.events import EventBus, Topic
from needled.procedure.machine import ProcedureMachine, State

#: The states in which the robot moves by itself.
MOVING = frozenset({State.CALIBRATING, State.POSITIONING, State.IDENTIFYING})


@dataclass(frozen=True)
class Progress:
    activity: str  # the state: CALIBRATING, POSITIONING or IDENTIFYING
    stage: str  # what it is doing, in words ("zeroing Joint_0 (group 1 of 3)")
    # The move under way: its duration (s) and its start (unix s); 0 between moves (the
    # camera measuring, the MCU declaring a count).
    move_s: float
    move_started_unix_s: float


PROGRESS_TOPIC = Topic("procedure.progress", Progress)


class ProgressReporter:
    def __init__(self, bus: EventBus, machine: ProcedureMachine) -> None:
        self._bus = bus
        self._machine = machine
        self._last: Progress | None = None

    @property
    def current(self) -> Progress | None:
        """The latest progress of the state the machine is in now (None outside one)."""
        last = self._last
        if last is None or last.activity != self._machine.state.value:
            return None
        return last

    def stage(self, text: str) -> None:
        """A new stage begins (no move under way yet)."""
        self._publish(Progress(self._machine.state.value, text, 0.0, time.time()))

    def on_move(self, duration_s: float) -> None:
        """The controller's every MOVE sent (its duration): within the current stage."""
        now = time.time()
        state = self._machine.state.value
        base = self.current
        stage = base.stage if base is not None else state.lower()
        self._publish(Progress(state, stage, duration_s, now))

    def _publish(self, p: Progress) -> None:
        if self._machine.state not in MOVING:
            return
        self._last = p
        self._bus.publish(PROGRESS_TOPIC, p)
