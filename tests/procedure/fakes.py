"""One fake robot for the calibration and positioning tests: the MCU's counts, where the
motors truly are, and a camera that sees them (through an optional distortion)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

from needled.kinematics.steps import StepModel
from needled.procedure.observe import Averaged, MeasurementError


class FakeRobot:
    """Plays the motion controller and the joint observer. ``true_steps`` is each motor's
    position in steps from its joint's zero; the MCU counts from 0 at the start. The camera
    reads ``camera(joint, true steps)`` (the truth unless a test says otherwise)."""

    def __init__(self, steps: StepModel, true_steps: dict[int, float]) -> None:
        self.steps = steps
        self.counts = dict.fromkeys(steps.channels, 0)
        self.true = {c: float(true_steps.get(c, 0.0)) for c in steps.channels}
        self.camera: Callable[[str, float], float] = lambda joint, seen: seen
        # Whether the camera cannot read a joint at its true position (a hidden marker):
        # a reading that asks for it times out.
        self.hidden: Callable[[str, float], bool] = lambda joint, true_steps: False
        self.moves: list[dict[int, int]] = []
        self.declared: list[dict[int, int]] = []
        self.released = 0  # calls of release_limits (before squaring a coupled pair)
        # What was done, in order: ("move", targets) and ("measure", joints, frames).
        self.log: list[tuple[object, ...]] = []
        # Each camera frame's error on a joint (steps, 1 sigma), and the frames each reading
        # took (fewer than asked where a sequential reading was answered early).
        self.frame_sigma_steps = 0.001
        self.taken: list[int] = []
        # Where each reading was told its joints lie (the observer's ``near``).
        self.near: list[dict[str, tuple[float, float]]] = []
        self.max_sigma: list[dict[str, float]] = []
        # Channels whose motor powered up two phases off its valves: its first step goes
        # the other way (the motor ends 2 steps off its count), later ones follow.
        self.wrong_first_step: set[int] = set()

    # the controller's interface
    @property
    def reported_steps(self) -> dict[int, int]:
        return dict(self.counts)

    async def move_steps(self, targets: dict[int, int], rate_hz: float | None = None) -> None:
        self.moves.append(dict(targets))
        self.log.append(("move", dict(targets)))
        for c, t in targets.items():
            d = t - self.counts[c]
            if d and c in self.wrong_first_step:
                self.wrong_first_step.discard(c)
                d -= 2 if d > 0 else -2
            self.true[c] += d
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
        self,
        joints: Sequence[str],
        frames: int,
        timeout_s: float,
        *,
        answered: Callable[[dict[str, Averaged]], bool] | None = None,
        min_frames: int | None = None,
        settle_s: float = 0.1,
        near: Mapping[str, tuple[float, float]] | None = None,
        max_sigma: Mapping[str, float] | None = None,
    ) -> dict[str, Averaged]:
        """The camera's mean over ``frames`` frames, or a sequential reading's: from
        ``min_frames`` on, one frame at a time until ``answered`` (the standard error
        falling as ``frame_sigma_steps`` / sqrt(frames); the mean is the truth)."""
        self.log.append(("measure", tuple(joints), frames))
        self.near.append(dict(near or {}))
        self.max_sigma.append(dict(max_sigma or {}))
        unread = [
            s.joint
            for s in self.steps.channels.values()
            if s.joint in joints and self.hidden(s.joint, self.true[s.channel])
        ]
        if unread:
            raise MeasurementError(f"camera did not measure {', '.join(unread)}")
        n = frames if answered is None else min(min_frames or frames, frames)
        while True:
            out = {}
            for spec in self.steps.channels.values():
                if spec.joint in joints:
                    q = spec.sign * self.camera(spec.joint, self.true[spec.channel]) * spec.step
                    spread = self.frame_sigma_steps * spec.step
                    out[spec.joint] = Averaged(spec.joint, q, spread / n**0.5, spread, n)
            if answered is None or n >= frames or answered(out):
                self.taken.append(n)
                return out
            n += 1
