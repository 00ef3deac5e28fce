"""The stop bench's trials: what one records, and the probe that fires at the moment inside
a calibration or positioning where the stop is to land (needled/bench/stop.py runs them)."""

from __future__ import annotations

import asyncio
import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from needled.daemon import Daemon
from needled.motion.stack import MotionStack
from needled.procedure.position import lost_step_tolerance

# The middle motor (one motor, no coupled partner) slips for a correction: past the
# lost-step tolerance by at least half a step (slip_steps), under the following-error limit.
SLIP_CHANNEL = 3
# A positioning trial's move is this many steps on its longest channel (1 to 2.5 s at 8 Hz):
# long enough for a moment inside it, short enough for many trials.
MOVE_STEPS = (8, 20)


class MomentMissed(Exception):
    """The motion ended before the moment came (a move shorter than the random delay into
    it): no stop was sent, so the trial is run again, and the miss counted."""


@dataclass
class Trial:
    state: str
    moment: str
    interface: str
    stop_ms: float | None = None
    ack_ms: float | None = None
    steps_after_stop: int | None = None
    motors_moved_after_stop: bool | None = None
    # Which true motors moved after the acknowledgment: "channel/motor: before->after".
    moved: list[str] | None = None
    latched: str | None = None
    failure: str | None = None


class Moment:
    """Fires once when the daemon reaches ``moment`` (from the controller's phase and the
    observer's measuring count), and says when."""

    def __init__(self, d: Daemon, moment: str, rng: np.random.Generator) -> None:
        self._d = d
        self.moment = moment
        self.reached = asyncio.Event()
        self._moves = 0
        self._rng = rng
        self._tasks: set[asyncio.Task[Any]] = set()

    def _into_move(self, within_s: float) -> None:
        """Reach the moment a random time into the move (a step is 125 ms at 8 Hz: a STOP
        right at the start would always land before the first step), if still moving."""

        def check() -> None:
            if self._stack().controller.phase == "moving":
                self.reached.set()

        delay_s = float(self._rng.uniform(0.0, within_s))
        asyncio.get_running_loop().call_later(delay_s, check)

    def _stack(self) -> MotionStack:
        stack = self._d.motion.stack
        assert stack is not None
        return stack

    def on_phase(self, phase: str) -> None:
        if self.reached.is_set():
            return
        if phase == "commanding":
            self._moves += 1
        if self.moment == "command" and phase == "commanding":
            # Just after the first MOVE's ACK: the next poll sees the link's state.
            asyncio.get_running_loop().call_later(0.005, self.reached.set)
        elif self.moment == "move" and phase == "moving":
            self._into_move(0.4)
        elif self.moment == "correction" and phase == "moving" and self._moves == 1:
            sim = self._d.sim
            assert sim is not None and sim.client is not None
            # A load beats the piston: steps lost that the MCU never knows of.
            task = asyncio.get_running_loop().create_task(
                sim.client.request("slip", channel=SLIP_CHANNEL, steps=slip_steps(self._d))
            )
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)
        elif self.moment == "correction" and phase == "declaring":
            # The lost step found: the MCU is being told the camera's count, and the
            # correction move follows. A one-step move is over in a few ms, so this is the
            # window a STOP can land in.
            self.reached.set()

    async def watch_camera(self) -> None:
        observer = self._d.service._observer
        while self.moment == "camera" and not self.reached.is_set():
            if observer.measuring and self._stack().controller.phase == "idle":
                await asyncio.sleep(0.03)  # a frame or so into the measurement
                self.reached.set()
                return
            await asyncio.sleep(0.002)


def slip_steps(d: Daemon) -> int:
    """A slip the positioning check must see as lost steps: past its tolerance for
    ``SLIP_CHANNEL`` by half a step or more, each slip the other way from the last.

    Past it: on a robot that is not identified the tolerance is widened by the URDF's own
    error (1.7-1.8 steps on the walk's robot), and a 1-step slip went uncorrected; the trial
    ran again, its slips adding up (9 tries for 5 trials). Alternating: the STOP lands while
    the slip is being corrected, so the robot stays slipped; always the same way, the walk's
    slips carried the channel to its travel's end (a later calibration's move was refused
    OUT_OF_RANGE, -49 -> -51). Alternating bounds that at one slip whatever the sign
    convention between the simulator's rack and the counts."""
    steps = d.service.controller.steps
    pipeline = d.vision.pipeline if d.vision is not None else None
    latest = pipeline.latest if pipeline is not None else None
    reading = latest.reading(steps.channels[SLIP_CHANNEL].joint) if latest else None
    # What positioning's check takes as the reading's sigma (observe: check_sigma).
    sigma = reading.check_sigma if reading is not None and reading.valid else 0.0
    size = math.ceil(lost_step_tolerance(d.cfg.procedure, steps, SLIP_CHANNEL, sigma) + 0.5)
    return size if next(_SLIPS) % 2 == 0 else -size


_SLIPS = itertools.count()  # slips made by this process's walks (their direction alternates)
