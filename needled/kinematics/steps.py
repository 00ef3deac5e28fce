"""Joints ↔ motor steps (the contract with the motion controller).

A *channel* is one firmware valve pair. Every motor listed in ``[[kinematics.motors]]``
drives one URDF joint; motors on the same channel are coupled (they step together), motors
of one joint on different channels are a decoupled pair (each gets the same nominal count;
the controller may trim them apart). Joint values are in URDF units: metres for prismatic
joints, radians for revolute ones. Step counts are integers in the firmware's coordinate::

    steps = zero_offset_steps + sign * joint_value / step      (sign = -1 if invert)

Usage::

    sm = StepModel.from_config(cfg.kinematics, robot_model)
    steps = sm.joints_to_steps({"Joint_0": 0.1, ...})    # {channel: int}, nearest step
    joints = sm.steps_to_joints(steps)                     # {joint: value}
    lo, hi = sm.channel_limits_steps[1]                    # inclusive, inside URDF limits

The step-aware planner (choosing the integer step combination that minimises the tip
error) is :mod:`needled.kinematics.stepplan`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from needled.kinematics.model import RobotModel
from needled.kinematics.settings import KinematicsConfig

_EPS = 1e-9


@dataclass(frozen=True)
class ChannelSpec:
    """One firmware channel: the joint it moves, its motors and its step geometry."""

    channel: int
    joint: str
    motors: tuple[str, ...]
    step: float  # joint units (m or rad) per step
    # Channel count at joint zero. An integer from config; calibration makes it fractional,
    # because the rack's teeth need not line up with the joint's zero.
    zero_offset_steps: float
    sign: int  # +1, or -1 when the motor counts against the joint axis
    lower_steps: int  # inclusive range that keeps the joint inside its URDF limits
    upper_steps: int
    joint_lower: float  # the joint's URDF limits (m or rad)
    joint_upper: float

    def to_steps_float(self, value: Any) -> Any:
        """Fractional steps of a joint value (float or numpy array)."""
        return self.zero_offset_steps + self.sign * value / self.step

    def to_joint(self, steps: Any) -> Any:
        return self.sign * (steps - self.zero_offset_steps) * self.step


def _with_zero(spec: ChannelSpec, zero: float) -> ChannelSpec:
    """``spec`` with zero count ``zero`` and the whole-step range inside the URDF limits."""
    a = zero + spec.sign * spec.joint_lower / spec.step
    b = zero + spec.sign * spec.joint_upper / spec.step
    lo, hi = min(a, b), max(a, b)
    return replace(
        spec,
        zero_offset_steps=zero,
        lower_steps=math.ceil(lo - _EPS),
        upper_steps=math.floor(hi + _EPS),
    )


class StepModel:
    """Mapping between actuated joint values and integer channel step counts."""

    def __init__(self, channels: dict[int, ChannelSpec]) -> None:
        self.channels = dict(sorted(channels.items()))
        self.joint_channels: dict[str, tuple[int, ...]] = {}
        for ch in self.channels.values():
            self.joint_channels[ch.joint] = (*self.joint_channels.get(ch.joint, ()), ch.channel)
        self.channel_limits_steps = {
            c: (s.lower_steps, s.upper_steps) for c, s in self.channels.items()
        }

    @property
    def joints(self) -> tuple[str, ...]:
        """Actuated joints (those driven by at least one channel)."""
        return tuple(self.joint_channels)

    @classmethod
    def from_config(cls, cfg: KinematicsConfig, model: RobotModel) -> StepModel:
        """Build from ``[[kinematics.motors]]``; checks joints exist and coupled motors agree."""
        groups: dict[int, list] = {}
        for m in cfg.motors:
            groups.setdefault(m.channel, []).append(m)
        channels: dict[int, ChannelSpec] = {}
        for ch, motors in groups.items():
            first = motors[0]
            keys = {(m.joint, m.step_mm, m.step_rad, m.zero_offset_steps, m.invert) for m in motors}
            if len(keys) != 1:
                names = ", ".join(m.name for m in motors)
                raise ValueError(
                    f"kinematics.motors: motors on channel {ch} ({names}) are coupled and must "
                    "share joint, step size, zero offset and direction"
                )
            info = model.joints.get(first.joint)
            if info is None:
                raise ValueError(f"kinematics.motors.{first.name}: no joint {first.joint!r}")
            if info.kind == "prismatic" and first.step_mm is None:
                raise ValueError(f"kinematics.motors.{first.name}: prismatic joint needs step_mm")
            if info.kind == "revolute" and first.step_rad is None:
                raise ValueError(f"kinematics.motors.{first.name}: revolute joint needs step_rad")
            step = first.step_mm / 1000.0 if first.step_mm is not None else float(first.step_rad)
            spec = ChannelSpec(
                channel=ch,
                joint=first.joint,
                motors=tuple(m.name for m in motors),
                step=step,
                zero_offset_steps=first.zero_offset_steps,
                sign=-1 if first.invert else 1,
                lower_steps=0,
                upper_steps=0,
                joint_lower=info.lower,
                joint_upper=info.upper,
            )
            channels[ch] = _with_zero(spec, float(first.zero_offset_steps))
        return cls(channels)

    def calibrated(self, zero_offsets_steps: Mapping[int, float]) -> StepModel:
        """This model with the zero counts measured by calibration (channel → fractional
        count at joint zero); step limits are recomputed so they stay inside the URDF's."""
        channels = dict(self.channels)
        for c, zero in zero_offsets_steps.items():
            if c not in channels:
                raise KeyError(f"no channel {c}")
            if not math.isfinite(zero):
                raise ValueError(f"channel {c}: zero offset {zero!r} is not finite")
            channels[c] = _with_zero(channels[c], float(zero))
        return StepModel(channels)

    def joints_to_steps_float(self, joints: dict[str, float]) -> dict[int, float]:
        """Exact (fractional) step counts of ``joints``; every actuated joint is required."""
        out = {}
        for c, spec in self.channels.items():
            if spec.joint not in joints:
                raise KeyError(f"joint {spec.joint!r} (channel {c}) missing")
            out[c] = spec.to_steps_float(joints[spec.joint])
        return out

    def joints_to_steps(self, joints: dict[str, float]) -> dict[int, int]:
        """Nearest whole step count per channel, clamped to :attr:`channel_limits_steps`."""
        out = {}
        for c, s in self.joints_to_steps_float(joints).items():
            lo, hi = self.channel_limits_steps[c]
            out[c] = min(hi, max(lo, round(s)))
        return out

    def steps_to_joints(self, steps: Mapping[int, float]) -> dict[str, float]:
        """Joint values of channel step counts; a decoupled pair reports its mean."""
        out: dict[str, float] = {}
        for joint, chans in self.joint_channels.items():
            vals = [self.channels[c].to_joint(steps[c]) for c in chans if c in steps]
            if not vals:
                raise KeyError(f"no step count for joint {joint!r} (channels {chans})")
            out[joint] = sum(vals) / len(vals)
        return out

    def quantize(self, joints: dict[str, float]) -> dict[str, float]:
        """The joint values the motors can actually hold nearest to ``joints``."""
        return self.steps_to_joints(self.joints_to_steps(joints))

    def step_size(self, joint: str) -> float:
        """Step of ``joint`` in its units (m or rad); the first channel's for a pair."""
        return self.channels[self.joint_channels[joint][0]].step
