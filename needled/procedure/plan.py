"""A plan: the needle line to one target the planner found (or why none), as the procedure
holds it, journals it and publishes it (``procedure.plan``) for the view and the API."""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Any

from needled.events import Topic
from needled.kinematics.stepplan import StepPlan


@dataclass(frozen=True)
class Plan:
    plan_id: str
    created_unix_s: float
    frame: str
    target_robot_mm: tuple[float, float, float]
    entry_robot_mm: tuple[float, float, float] | None
    step_plan: StepPlan = field(repr=False)
    # The joints measured in radians (from the URDF's joint types): how values are named.
    revolute: frozenset[str] = frozenset()
    # What a planning client needs to check the plan on its own: the target (and entry) as
    # it sent them, in its frame; the registration that took them to the robot's frame
    # (None for robot-frame requests); the step model's zero counts the steps count from
    # (fractional once calibrated: channel -> count at joint zero).
    requested_target_mm: tuple[float, float, float] | None = None
    requested_entry_mm: tuple[float, float, float] | None = None
    registration: dict[str, Any] | None = None
    zero_offsets_steps: dict[int, float] = field(default_factory=dict)
    # The electrode of a multi-electrode set this plan positions ("<set>/<n>"), if any.
    electrode: str | None = None

    @property
    def reachable(self) -> bool:
        return self.step_plan.reachable

    def as_dict(self) -> dict[str, Any]:
        sp = self.step_plan
        out: dict[str, Any] = {
            "plan_id": self.plan_id,
            "created_unix_s": self.created_unix_s,
            "frame": self.frame,
            "target_mm": list(self.requested_target_mm or self.target_robot_mm),
            "entry_mm": _listed(self.requested_entry_mm)
            if self.requested_target_mm
            else _listed(self.entry_robot_mm),
            "registration": self.registration,
            "zero_offsets_steps": {str(c): z for c, z in sorted(self.zero_offsets_steps.items())},
            "target_robot_mm": list(self.target_robot_mm),
            "entry_robot_mm": list(self.entry_robot_mm) if self.entry_robot_mm else None,
            "reachable": sp.reachable,
            "reason": sp.reason or None,
            "electrode": self.electrode,
        }
        if sp.reachable:
            out.update(
                steps={str(c): s for c, s in sp.steps.items()},
                joints=joint_values(sp.joints, self.revolute),
                insertion_depth_mm=round(sp.insertion_depth_mm, 4),
                predicted_tip_error_mm=round(sp.tip_error_mm, 4),
                # Only a line request has an entry point to deviate from.
                entry_deviation_mm=None
                if self.entry_robot_mm is None or math.isnan(sp.entry_deviation_mm)
                else round(sp.entry_deviation_mm, 4),
            )
        return out


def _listed(point: tuple[float, float, float] | None) -> list[float] | None:
    return list(point) if point is not None else None


@dataclass(frozen=True)
class PlanChange:
    """The current plan changed: a new one, or None (cancelled, done, dropped by a latch)."""

    plan: Plan | None


PLAN_TOPIC: Topic[PlanChange] = Topic("procedure.plan", PlanChange)


def joint_values(joints: dict[str, float], revolute: Collection[str]) -> dict[str, float]:
    """Joint values with their unit in the key (``Joint_0_rad``, ``Joint_1_1_mm``)."""
    out = {}
    for name, v in joints.items():
        if name in revolute:
            out[f"{name}_rad"] = round(v, 6)
        else:
            out[f"{name}_mm"] = round(v * 1000.0, 4)
    return out
