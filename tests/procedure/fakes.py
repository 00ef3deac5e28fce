"""One fake robot for the calibration and positioning tests: the MCU's counts, where the
motors truly are, and a camera that sees them (through an optional distortion)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from needled.kinematics.steps import StepModel
from needled.procedure.observe import Averaged


class FakeRobot:
    """Plays the motion controller and the joint observer. ``true_steps`` is each motor's
    position in steps from its joint's zero; the MCU counts from 0 at the start. The camera
    reads ``camera(joint, true steps)`` (the truth unless a test says otherwise)."""

    def __init__(self, steps: StepModel, true_steps: dict[int, float]) -> None:
        self.steps = steps
        self.counts = dict.fromkeys(steps.channels, 0)
        self.true = {c: float(true_steps.get(c, 0.0)) for c in steps.channels}
        self.camera: Callable[[str, float], float] = lambda joint, seen: seen
        self.moves: list[dict[int, int]] = []
        self.declared: list[dict[int, int]] = []
        self.released = 0  # calls of release_limits (before squaring a coupled pair)
        # What was done, in order: ("move", targets) and ("measure", joints, frames).
        self.log: list[tuple[object, ...]] = []

    # the controller's interface
    @property
    def reported_steps(self) -> dict[int, int]:
        return dict(self.counts)

    async def move_steps(self, targets: dict[int, int], rate_hz: float | None = None) -> None:
        self.moves.append(dict(targets))
        self.log.append(("move", dict(targets)))
        for c, t in targets.items():
            self.true[c] += t - self.counts[c]
            self.counts[c] = t

    async def release_limits(self) -> None:
        self.released += 1

    async def declare_position(
        self, counts: dict[int, int], step_model: StepModel | None = None
    ) -> None:
        # The MCU is told where it is: the count changes, the motor does not.
        if step_model is not None:
            self.steps = step_model
        self.declared.append(dict(counts))
        self.counts.update(counts)

    # the observer's interface
    async def measure(
        self, joints: Sequence[str], frames: int, timeout_s: float
    ) -> dict[str, Averaged]:
        self.log.append(("measure", tuple(joints), frames))
        out = {}
        for spec in self.steps.channels.values():
            if spec.joint in joints:
                q = spec.sign * self.camera(spec.joint, self.true[spec.channel]) * spec.step
                out[spec.joint] = Averaged(spec.joint, q, 1e-7, 1e-6, frames)
        return out
