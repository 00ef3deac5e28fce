"""Insertion: the clinician pushes the needle by hand along the line the robot holds.

The robot never moves the needle along its axis. Once POSITIONED, guidance gives the depth
to push: the planned depth below the skin and, what the hand measures, the push from the
top guide to the tip. The clinician confirms each step (start, complete, retract, needle
out); the transition table decides what each confirmation may do, and only "needle out"
lets the robot move again. At "complete" the final needle is journaled: the plan's
predicted tip error, the depth the camera measured and, in simulation, the true tip and
depth of the simulated hand's insertion.

Where the URDF has a needle-hub marker (and ``[vision.pairs]`` measures the insertion
joint from it), the camera measures the push live (needled/procedure/depth.py); without
one, or while the hub is out of view, ``measured_depth_mm`` is None rather than a repeat
of the plan's number.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from needled.journal import Journal
from needled.kinematics.needle_line import NeedleLine
from needled.kinematics.stepplan import StepPlan
from needled.procedure.depth import LiveDepth
from needled.procedure.frames import pose_from_line
from needled.procedure.machine import NEEDLE_FREED, ProcedureMachine, State
from needled.procedure.tip_bound import TipErrorSources, tip_error_bound_mm

if TYPE_CHECKING:
    from needled.procedure.plan import Plan

GUIDED_STATES = (State.POSITIONED, State.INSERTING, State.INSERTED)
BOUND_INCLUDES = ("camera-predicted error", "guide play", "hand depth", "model error")
# Said in place of "model error" while the robot is not identified: its model is the URDF as
# given, whose error at the tip is several times an identified robot's.
UNIDENTIFIED_MODEL = "model error (not identified: the URDF as given)"


@dataclass(frozen=True)
class TrueNeedle:
    """Where the simulated hand truly put the needle: tip (robot frame, mm) and depth below
    the skin along the real needle (mm)."""

    tip_mm: tuple[float, float, float]
    depth_mm: float


class SimulatedHand(Protocol):
    """In simulation, the clinician's hand (wired by the daemon; absent on hardware). Each
    call is the simulator's extra: one that fails never fails the clinician (None)."""

    async def load(self, planned: dict[str, float], push_m: float, roll_rad: float = 0.0) -> None:
        """A needle through the guides, tip on the skin; the hand starts pushing it
        ``push_m`` past the top guide along the line the robot truly holds (turned
        ``roll_rad`` about its axis from the URDF's hub place)."""

    async def complete(self, planned: dict[str, float], push_m: float) -> TrueNeedle | None:
        """The push is done: where the tip truly is."""

    async def push(self, push_m: float) -> None:
        """The hand moves the needle it holds to ``push_m`` past the top guide, at once, and
        holds it there (identification's needle line)."""

    async def withdraw(self) -> None:
        """The hand starts pulling the needle out."""

    async def remove(self) -> None:
        """The needle leaves the guides."""


class NeedleGeometry(NeedleLine):
    """The needle line, and where it meets the plan's depth and the skin."""

    def tip_mm(self, joints: dict[str, float], plan: StepPlan) -> np.ndarray:
        """Where the tip reaches when pushed the plan's depth along the line the actuated
        ``joints`` hold."""
        top, bottom = self.held_line_mm(joints, plan.joints)
        axis = (bottom - top) / np.linalg.norm(bottom - top)
        return top + axis * self.top_to_tip_m(plan.joints) * 1000.0

    def pose_at_skin(self, joints: dict[str, float]) -> np.ndarray | None:
        """The needle line where it crosses the skin (z = 0), z axis into the patient."""
        line = self.line_mm(joints)
        if line is None:
            return None
        top, bottom = line
        d = bottom - top
        at_skin = top + d * (top[2] / (top[2] - bottom[2])) if top[2] != bottom[2] else top
        return pose_from_line(at_skin, d)


class Insertion:
    """Guidance, the clinician's confirmations, and the final needle record."""

    def __init__(
        self,
        machine: ProcedureMachine,
        journal: Journal,
        geometry: NeedleGeometry,
        sources: TipErrorSources,
        hand: SimulatedHand | None = None,
        depth: LiveDepth | None = None,
        unidentified_model_tip_sigma_mm: float | None = None,
        identified: Callable[[], bool] = lambda: True,
    ) -> None:
        """``sources`` are those of an identified robot; while ``identified()`` says it is
        not, the model's error at the tip is ``unidentified_model_tip_sigma_mm`` instead."""
        self._machine = machine
        self._journal = journal
        self._geo = geometry
        self._sources = sources
        self._unidentified = (
            None
            if unidentified_model_tip_sigma_mm is None
            else dataclasses.replace(sources, model_tip_sigma_mm=unidentified_model_tip_sigma_mm)
        )
        self._identified = identified
        self._hand = hand
        self.depth = depth
        # Where the simulated hand put the tip (robot frame, mm); simulation only.
        self.true_tip_mm: tuple[float, float, float] | None = None
        # The insertion's result as journaled (needle.final), shown at INSERTED until the
        # needle leaves the guides.
        self.final: dict[str, Any] | None = None

    def guidance(
        self, plan: Plan | None, positioned_tip_error_mm: float | None = None
    ) -> dict[str, Any]:
        """What the clinician needs to push the needle: the depth, from the skin and guide,
        and how far from the target the line the camera measured would put the tip."""
        if plan is None or self._machine.state not in GUIDED_STATES:
            return {"active": False}
        sp = plan.step_plan
        return {
            "active": True,
            "plan_id": plan.plan_id,
            "insertion_depth_mm": round(sp.insertion_depth_mm, 2),
            "push_from_top_guide_mm": round(self._geo.top_to_tip_m(sp.joints) * 1000.0, 2),
            "predicted_tip_error_mm": None
            if positioned_tip_error_mm is None
            else round(positioned_tip_error_mm, 3),
            "tip_error_bound_95_mm": round(self.bound_mm(plan, positioned_tip_error_mm), 2),
            "bound_includes": self.bound_includes(),
            **self.measured_depth(plan),
        }

    def measured_depth(self, plan: Plan) -> dict[str, Any]:
        """The push and the depth below the skin as the camera measures them now (mm), how
        far is left to the plan's, and why there is no figure when there is none."""
        sp = plan.step_plan
        none: dict[str, Any] = {
            "measured_push_from_top_guide_mm": None,
            "measured_depth_mm": None,
            "measured_depth_sigma_mm": None,
            "depth_to_go_mm": None,
        }
        if self.depth is None:
            return {**none, "depth_measure": "no camera: the depth is not measured"}
        if self.depth.frames == 0:
            return {**none, "depth_measure": "no camera frame yet"}
        if not self.depth.configured:
            return {**none, "depth_measure": "no needle-hub marker on this robot"}
        reading = self.depth.latest()
        if reading is None and self.depth.refuted():
            return {**none, "depth_measure": "needle-hub disc not where the robot puts it"}
        if reading is None:
            return {**none, "depth_measure": "needle-hub marker not seen"}
        push_mm = self._geo.top_to_tip_m({**sp.joints, self.depth.joint: reading.q_m}) * 1000.0
        skin_mm = self._geo.top_to_tip_m(sp.joints) * 1000.0 - sp.insertion_depth_mm
        depth_mm = push_mm - skin_mm
        return {
            "measured_push_from_top_guide_mm": round(push_mm, 2),
            "measured_depth_mm": round(depth_mm, 2),
            "measured_depth_sigma_mm": round(reading.sigma_m * 1000.0, 2),
            "depth_to_go_mm": round(sp.insertion_depth_mm - depth_mm, 2),
            "depth_measure": f"needle-hub marker, median of {reading.frames} frames",
        }

    def sources(self) -> TipErrorSources:
        """What the camera cannot see, for the robot as it is known now."""
        if self._unidentified is not None and not self._identified():
            return self._unidentified
        return self._sources

    def bound_includes(self) -> tuple[str, ...]:
        if self.sources() is self._unidentified:
            return (*BOUND_INCLUDES[:-1], UNIDENTIFIED_MODEL)
        return BOUND_INCLUDES

    def bound_mm(self, plan: Plan, positioned_tip_error_mm: float | None) -> float:
        """95 % bound on the true tip error: the camera's prediction after the move (the
        plan's own before it) and what the camera cannot see (needled/procedure/tip_bound.py)."""
        sp = plan.step_plan
        line = self._geo.line_mm(sp.joints)
        if line is None:
            raise RuntimeError("a plan without a needle line")
        spacing_mm = float(np.linalg.norm(line[1] - line[0]))
        below_mm = self._geo.top_to_tip_m(sp.joints) * 1000.0 - spacing_mm
        seen = sp.tip_error_mm if positioned_tip_error_mm is None else positioned_tip_error_mm
        return tip_error_bound_mm(seen, spacing_mm, below_mm, self.sources())

    async def act(
        self, action: str, actor: str, plan: Plan | None, positioned_tip_error_mm: float | None
    ) -> str:
        """Fire the transition the clinician confirmed; returns its trigger."""
        trigger = {
            "start": "insert",
            "complete": "insertion_complete",
            "retract": "retract",
            # Out of the patient: READY, or UNCALIBRATED if the zero was lost meanwhile.
            "retracted": "retraction_done"
            if self._machine.position_known
            else "retraction_done_uncalibrated",
            # Left in the patient (one of a set); the caller records it as an obstacle.
            "release": "release_needle"
            if self._machine.position_known
            else "release_needle_uncalibrated",
        }[action]
        if not self._machine.can(trigger):
            raise self._machine.refuse(trigger)
        if trigger == "insertion_complete":
            assert plan is not None  # INSERTING is reached only through a plan
            await self._record_final_needle(plan, actor, positioned_tip_error_mm)
        await self._machine.fire(trigger, f"{action} confirmed by {actor}", actor)
        hand = self._hand
        if hand is not None and trigger == "insert" and plan is not None:
            sp = plan.step_plan
            await hand.load(dict(sp.joints), self._geo.top_to_tip_m(sp.joints))
        elif hand is not None and trigger == "retract":
            await hand.withdraw()
        if trigger in NEEDLE_FREED:
            # Out of the robot's guides (withdrawn, or let go of in the patient): the
            # simulated hand holds no needle in them any more.
            self.true_tip_mm = None
            self.final = None
            if hand is not None:
                await hand.remove()
        return trigger

    async def _record_final_needle(
        self, plan: Plan, actor: str, positioned_tip_error_mm: float | None
    ) -> None:
        sp = plan.step_plan
        record: dict[str, Any] = {
            "plan_id": plan.plan_id,
            "target_robot_mm": list(plan.target_robot_mm),
            "predicted_tip_error_mm": sp.tip_error_mm,
            "camera_predicted_tip_error_mm": positioned_tip_error_mm,
            "tip_error_bound_95_mm": self.bound_mm(plan, positioned_tip_error_mm),
            "actor": actor,
        }
        # As the clinician saw it when confirming (before the simulated hand finishes).
        seen = self.measured_depth(plan)
        for key in ("measured_depth_mm", "measured_depth_sigma_mm", "depth_measure"):
            record[key] = seen[key]
        truth = None
        if self._hand is not None:
            truth = await self._hand.complete(dict(sp.joints), self._geo.top_to_tip_m(sp.joints))
        if truth is not None:
            self.true_tip_mm = truth.tip_mm
            record["sim_true_tip_mm"] = list(truth.tip_mm)
            record["sim_true_error_mm"] = float(
                np.linalg.norm(np.subtract(truth.tip_mm, plan.target_robot_mm))
            )
            record["sim_true_depth_mm"] = truth.depth_mm
        await self._journal.append("needle.final", record)
        self.final = {**record, "time_unix_s": time.time()}
