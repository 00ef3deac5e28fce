"""The simulated robot's truth: where the T-26 motors really are.

The simulated MCU tells :class:`SimMotors` every valve-phase change; the motors follow it
the way a real pneumatic stepper does, with the errors that make the real robot hard:

- an unknown power-up position per motor (no encoder: the host only ever knows steps
  relative to power-up until it calibrates);
- coupled pairs (channels 1 and 2 drive two motors on one valve pair) that start apart
  and drift apart, since each motor loses steps on its own;
- lost steps when stepped faster than a threshold, and against the mechanical end stops;
- the valve phase itself (a reset that drops the valves to phase 0 can move a motor).

Read-only accessor for other simulators (vision renders markers at the TRUE joints):
:meth:`SimMotors.truth` returns one :class:`MotorTruth` per motor, and
:meth:`SimMotors.joint_positions` the true value of each channel's joint, both in SI units
(metres for the translations, radians for the rotation) = true steps × step size.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from needled.sim.settings import SimMotorsConfig

if TYPE_CHECKING:
    from needled.kinematics.model import RobotModel
    from needled.kinematics.steps import StepModel


@dataclass(frozen=True)
class MotorTruth:
    """One motor's true state. ``position`` is in ``unit`` ("m" or "rad") from joint zero."""

    channel: int
    motor: int
    joint: str
    steps: int  # true rack position in firmware steps (what a perfect calibration reads)
    position: float
    unit: str
    lost_steps: int


class SimMotors:
    """True positions of every motor, driven by valve phases. Event-loop owned, no I/O."""

    def __init__(
        self,
        config: SimMotorsConfig,
        rng: np.random.Generator,
        *,
        motors_per_channel: Sequence[int],
        step_size_si: Sequence[float],
        travel_steps: Sequence[tuple[int, int]],
        joints: Sequence[str],
        units: Sequence[str],
        zero_offset_steps: Sequence[float],
        signs: Sequence[int],
        pitch_scale: Sequence[Sequence[float]] | None = None,
        upper_stop_frac: Mapping[int, float] | None = None,
    ) -> None:
        """Per-channel sequences: motors on the channel, SI step size, the (lower, upper)
        travel in firmware steps (joint limits), the joint, its SI unit, and the step
        model's zero offset and sign (joint = sign * (steps - zero_offset) * step).

        As built (``[sim.build]``): ``pitch_scale`` is each motor's true step over the
        nominal one (its rack's pitch error); ``upper_stop_frac`` ends a channel's travel
        early, at that fraction of it from the lower end (a joint that cannot reach)."""
        n = len(motors_per_channel)
        lengths = {
            len(x) for x in (step_size_si, travel_steps, joints, units, zero_offset_steps, signs)
        }
        if lengths != {n}:
            raise ValueError("per-channel sequences must all have one entry per channel")
        self._zero = tuple(zero_offset_steps)
        self._sign = tuple(signs)
        self._cfg = config
        self._rng = rng
        self._motors = tuple(motors_per_channel)
        self._step = tuple(step_size_si)
        self._travel = tuple((int(a), int(b)) for a, b in travel_steps)
        self._joints = tuple(joints)
        self._units = tuple(units)
        self._pitch = (
            tuple(tuple(float(v) for v in row) for row in pitch_scale)
            if pitch_scale is not None
            else tuple((1.0,) * m for m in self._motors)
        )
        if [len(r) for r in self._pitch] != list(self._motors):
            raise ValueError("pitch_scale needs one entry per motor")
        self._upper_frac = dict(upper_stop_frac or {})
        self._steps: list[list[int]] = [[0] * m for m in self._motors]
        self._mech_phase: list[list[int]] = [[0] * m for m in self._motors]
        self._lost: list[list[int]] = [[0] * m for m in self._motors]
        # Fault injection: channels whose motors do not follow their valves (an air line
        # off or a jammed rack); every step they are driven is lost.
        self.stalled: set[int] = set()
        # Where the rack's teeth sit relative to the joint's zero: fixed by assembly, so drawn
        # once per robot, not per power-up. It makes the true zero fall between steps, as on
        # the real robot, so calibration must estimate a fraction of a step.
        g = config.grid_offset_max_steps
        self.grid_offset_steps = tuple(float(rng.uniform(-g, g)) for _ in self._motors)
        self.power_up()

    @property
    def channels(self) -> int:
        return len(self._motors)

    def power_up(self) -> None:
        """Place every motor at a new unknown position; the valves start in phase 0."""
        c = self._cfg
        for ch, count in enumerate(self._motors):
            k = c.power_up_offset_max_steps
            lo, hi = self._travel[ch]
            hi = min(hi, self._stops(ch)[1])
            base = self._zero[ch] + int(self._rng.integers(-k, k + 1))
            for m in range(count):
                off = 0
                if m > 0 and c.coupled_mismatch_max_steps > 0:
                    # |mismatch| in [min, max]: coupled motors never start exactly together.
                    j = c.coupled_mismatch_max_steps
                    i = min(c.coupled_mismatch_min_steps, j)
                    off = int(self._rng.integers(i, j + 1)) * int(self._rng.choice((-1, 1)))
                self._steps[ch][m] = int(np.clip(base + off, lo, hi))
                self._mech_phase[ch][m] = 0
                self._lost[ch][m] = 0

    def state(self) -> dict[str, Any]:
        """What survives a power cut of the simulator: where every rack and valve phase is,
        the steps lost so far, the stalled channels and this robot's rack offsets."""
        return {
            "layout": [list(self._joints), list(self._motors)],
            "steps": [list(x) for x in self._steps],
            "mech_phase": [list(x) for x in self._mech_phase],
            "lost": [list(x) for x in self._lost],
            "grid_offset_steps": list(self.grid_offset_steps),
            "stalled": sorted(self.stalled),
        }

    def restore(self, state: dict[str, Any]) -> bool:
        """Put the motors back where :meth:`state` saw them; False (and nothing changed)
        when the saved robot is laid out differently from this one."""
        if state.get("layout") != [list(self._joints), list(self._motors)]:
            return False
        self._steps = [[int(v) for v in row] for row in state["steps"]]
        self._mech_phase = [[int(v) % 4 for v in row] for row in state["mech_phase"]]
        self._lost = [[int(v) for v in row] for row in state["lost"]]
        self.grid_offset_steps = tuple(float(v) for v in state["grid_offset_steps"])
        self.stalled = {int(c) for c in state["stalled"]}
        return True

    def apply_phase(self, channel: int, phase: int, rate_hz: float) -> None:
        """The valves of ``channel`` now show Gray phase ``phase`` (0..3), stepped at rate_hz.

        A motor one phase behind steps forward, one ahead steps back; two apart is
        undefined for a T-26 and it stays. A step is lost (the motor stays but re-engages
        the rack in the new phase) above the rate threshold with the configured
        probability, or into an end stop.
        """
        lo, hi = self._stops(channel)
        for m in range(self._motors[channel]):
            diff = (phase - self._mech_phase[channel][m]) % 4
            self._mech_phase[channel][m] = phase % 4
            if diff not in (1, 3):
                continue
            delta = 1 if diff == 1 else -1
            new = self._steps[channel][m] + delta
            lost = not lo <= new <= hi or channel in self.stalled
            p = self._cfg.lost_step_probability_any_rate
            if rate_hz > self._cfg.lost_step_rate_threshold_hz:
                p = max(p, self._cfg.lost_step_probability)
            if not lost and p > 0.0:
                lost = bool(self._rng.random() < p)
            if lost:
                self._lost[channel][m] += 1
            else:
                self._steps[channel][m] = new

    def slip(self, channel: int, steps: int) -> None:
        """Fault injection: every motor of ``channel`` slips ``steps`` on its rack with no
        valve change (a load that beats the piston): steps lost that the MCU never knows."""
        lo, hi = self._stops(channel)
        for m in range(self._motors[channel]):
            self._steps[channel][m] = int(np.clip(self._steps[channel][m] + steps, lo, hi))
            self._lost[channel][m] += abs(steps)

    def _stops(self, channel: int) -> tuple[int, int]:
        """The mechanical end stops (true steps): beyond the travel by the margin, the upper
        one early where the build says so."""
        lo = self._travel[channel][0] - self._cfg.end_stop_margin_steps
        hi = self._travel[channel][1] + self._cfg.end_stop_margin_steps
        frac = self._upper_frac.get(channel)
        if frac is not None:
            lo_travel, hi_travel = self._travel[channel]
            hi = lo_travel + int(frac * (hi_travel - lo_travel))
        return lo, hi

    def truth(self) -> list[MotorTruth]:
        """Every motor's true state (read-only snapshot)."""
        return [
            MotorTruth(
                ch,
                m,
                self._joints[ch],
                self._steps[ch][m],
                self._to_joint(ch, self._steps[ch][m], m),
                self._units[ch],
                self._lost[ch][m],
            )
            for ch in range(self.channels)
            for m in range(self._motors[ch])
        ]

    def joint_positions(self, racks: Sequence[Sequence[int]] | None = None) -> dict[str, float]:
        """True joint value per channel's joint (SI): where the carriage's centre is, the
        mean of a coupled pair's two racks (their difference skews it: ``motor_positions``)."""
        return {
            self._joints[ch]: float(np.mean(row))
            for ch, row in enumerate(self.motor_positions(racks))
        }

    def motor_positions(self, racks: Sequence[Sequence[int]] | None = None) -> list[list[float]]:
        """Each motor's true rack position in its joint's SI unit, per channel (``racks``:
        at those rack steps instead of the present ones)."""
        steps = self._steps if racks is None else racks
        return [
            [self._to_joint(ch, s, m) for m, s in enumerate(steps[ch])]
            for ch in range(self.channels)
        ]

    def _to_joint(self, ch: int, steps: float, motor: int) -> float:
        grid = self.grid_offset_steps[ch]
        step = self._step[ch] * self._pitch[ch][motor]
        return self._sign[ch] * (steps + grid - self._zero[ch]) * step

    @classmethod
    def from_robot(
        cls,
        config: SimMotorsConfig,
        rng: np.random.Generator,
        step_model: StepModel,
        model: RobotModel,
        **as_built: Any,
    ) -> SimMotors:
        """Motors laid out as the robot's design says: channels 0..n-1 of the step model
        built from its config, each joint's unit from its URDF type; ``as_built`` as for
        the constructor (pitch_scale, upper_stop_frac)."""
        revolute = {j.name for j in model.joints.values() if j.kind == "revolute"}
        return cls.from_step_model(config, rng, step_model, revolute, **as_built)

    @classmethod
    def from_step_model(
        cls,
        config: SimMotorsConfig,
        rng: np.random.Generator,
        step_model: StepModel,
        revolute: Collection[str],
        **as_built: Any,
    ) -> SimMotors:
        """Motors laid out as ``step_model`` says; ``revolute`` joints are in radians."""
        specs = [step_model.channels[c] for c in sorted(step_model.channels)]
        if [s.channel for s in specs] != list(range(len(specs))):
            raise ValueError("step model channels must be 0..n-1")
        return cls(
            config,
            rng,
            motors_per_channel=[len(s.motors) for s in specs],
            step_size_si=[s.step for s in specs],
            travel_steps=[(s.lower_steps, s.upper_steps) for s in specs],
            joints=[s.joint for s in specs],
            units=["rad" if s.joint in revolute else "m" for s in specs],
            zero_offset_steps=[s.zero_offset_steps for s in specs],
            signs=[s.sign for s in specs],
            **as_built,
        )

    @classmethod
    def of_default_robot(cls, config: SimMotorsConfig, rng: np.random.Generator) -> SimMotors:
        """The shipped robot's motors (URDF and default config): for MCU tests and benches
        that need a robot, not a particular one."""
        from needled.kinematics.model import RobotModel
        from needled.kinematics.settings import KinematicsConfig
        from needled.kinematics.steps import StepModel

        model = RobotModel.load()
        return cls.from_robot(config, rng, StepModel.from_config(KinematicsConfig(), model), model)

    def true_steps(self, channel: int) -> tuple[int, ...]:
        """True rack positions (steps from joint zero) of the motors on ``channel``."""
        return tuple(self._steps[channel])
