"""Configuration section ``[kinematics]`` and its ``[[kinematics.motors]]`` entries."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from needled.settings_base import Section


class MotorConfig(Section):
    """One pneumatic stepper motor: which firmware channel drives it and which joint it moves.

    Motors that share a channel are coupled (one valve pair moves them together) and must
    agree on joint, step size, offset and direction. Give each motor of a pair its own
    channel to drive them decoupled.
    """

    name: str = Field(min_length=1, max_length=40)
    channel: int = Field(ge=0, le=15, description="firmware valve-pair channel")
    joint: str = Field(min_length=1, description="URDF joint this motor drives")
    step_mm: float | None = Field(default=None, gt=0.0, le=10.0, description="prismatic")
    step_rad: float | None = Field(default=None, gt=0.0, le=0.5, description="revolute")
    zero_offset_steps: int = Field(default=0, ge=-100_000, le=100_000)
    invert: bool = False

    @model_validator(mode="after")
    def _one_step_unit(self) -> MotorConfig:
        if (self.step_mm is None) == (self.step_rad is None):
            raise ValueError(f"motor {self.name!r}: give exactly one of step_mm / step_rad")
        return self


def _default_motors() -> list[MotorConfig]:
    return [
        MotorConfig(name="rotation", channel=0, joint="Joint_0", step_rad=2.68 / 340),
        MotorConfig(name="top_side_a", channel=1, joint="Joint_1_1", step_mm=0.625),
        MotorConfig(name="top_side_b", channel=1, joint="Joint_1_1", step_mm=0.625),
        MotorConfig(name="bottom_side_a", channel=2, joint="Joint_1_2", step_mm=0.625),
        MotorConfig(name="bottom_side_b", channel=2, joint="Joint_1_2", step_mm=0.625),
        MotorConfig(name="middle", channel=3, joint="Joint_3_1", step_mm=0.625),
    ]


class KinematicsConfig(Section):
    """Settings of the kinematics component (robot model, solvers, motor steps)."""

    urdf_path: str = Field(default="urdf/needle_robot.urdf", min_length=1)
    max_insertion_mm: float = Field(default=70.0, gt=0.0, le=500.0)
    target_only_rule: Literal["least_tilt", "least_motion"] = "least_tilt"
    line_tolerance_mm: float = Field(default=1e-6, gt=0.0, le=1.0)
    collision_check: bool = True
    numeric_restarts: int = Field(default=30, ge=0, le=1000)
    numeric_max_iterations: int = Field(default=100, ge=1, le=10_000)
    numeric_seed: int = Field(default=0, ge=0)
    step_search_window_steps: int = Field(default=60, ge=1, le=1000)
    step_tie_tolerance_mm: float = Field(default=0.01, ge=0.0, le=1.0)
    # This robot's identification (`needled identify`): marker places and step pitch as
    # measured; relative to the config file's folder; "" = the URDF and motors as given.
    identification_path: str = ""
    motors: list[MotorConfig] = Field(default_factory=_default_motors, min_length=1)

    @model_validator(mode="after")
    def _unique_motor_names(self) -> KinematicsConfig:
        names = [m.name for m in self.motors]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"kinematics.motors: duplicate motor names {dup}")
        return self
