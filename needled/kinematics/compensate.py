"""Plans for the robot as identified, from the closed form of its design.

The closed form (``ik.py``, ``stepplan.py``) needs the design's exact geometry: parallel
axes, guides on their tilt axes. An identified robot has its joints' origins turned a few
tenths of a degree (``identified.py``), which no closed form covers. So the design's planner
is asked for a shifted request, and the shift is found by iteration: plan the continuous
solution, see where the identified model (Pinocchio FK) puts the needle line for it, and
move the requested points by what that line misses them by. The model error changes slowly
with the joints, so the corrected request's whole-step search (over neighbouring steps)
picks what it would pick on the identified model; the plan is then re-evaluated there:
guides, the push from the top guide, the passive joints and every reported error are the
identified model's. Errors are in mm, joints in URDF units.
"""

from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray
from scipy.optimize import least_squares

from needled.kinematics.ik import PointMm
from needled.kinematics.lsq import gauss_newton
from needled.kinematics.model import BOTTOM_GUIDE, TIP_1, TIP_2, TOP_GUIDE, RobotModel
from needled.kinematics.stepplan import StepPlan, StepPlanner

# The request is corrected until a round moves it less than this (mm): far below a step's
# effect at the tip (~0.3 mm).
TOLERANCE_MM = 0.001
MAX_ROUNDS = 6
# A target-only plan's later rounds search this many steps either side of the first round's
# Joint_0 and bottom side counts. The identified test robot of test_compensate, 100 targets:
# tip error mean 0.078 mm at 4 (the window too tight for the shifted line), 0.042 at 10,
# 0.051 at 20 (and slower); searching the whole family, 0.096.
NEAR_WINDOW_STEPS = 10
# A target-only plan whose searched rounds miss by more than this (mm) is also planned
# holding the rule's line (:meth:`CompensatedPlanner.plan_target`). Below it the held line
# does not pay for its ~3.5 ms: on a learned robot (seed 4300, 149 target-only requests)
# the searched plans missed by 0.020 mm at p50, 0.068 at p95, the held line was better in
# 3 by at most 0.020 mm, and skipping it where the search reached 0.05 skipped 133 and lost
# at most 0.007 mm (diag).
HOLD_LINE_ABOVE_MM = 0.05
# Settled by the needle (the needle slides follow from the push).
FREE = ("Joint_2_1", "Joint_2_2", "Joint_3_2")
# Settlings kept, by joints: a target-only plan asks for some 7, ~0.4 ms each, and a quarter
# of them settle joints it settled before (its held line's first round is its first plan;
# an unsettled iteration comes back to earlier plans).
SETTLED_KEPT = 64
_PRISMATIC = {"JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}

Vec = NDArray[np.float64]


def _miss_mm(p: Vec, top: Vec, bottom: Vec, level: bool = False) -> Vec:
    """From the line through ``top`` and ``bottom`` to ``p`` (mm): perpendicular to it, or
    with ``level`` in the horizontal plane through ``p`` (a target's depth is asked for:
    the needle may pass it anywhere along its line, but a deeper request can leave the
    needle's reach)."""
    axis = (bottom - top) / np.linalg.norm(bottom - top)
    w = p - top
    if level and abs(axis[2]) > 1e-9:
        return np.asarray(w - (w[2] / axis[2]) * axis, dtype=np.float64)
    return np.asarray(w - (w @ axis) * axis, dtype=np.float64)


@dataclass(frozen=True)
class FreeJoints:
    """A model's passive joints that the needle settles (:data:`FREE` that it has): their
    names, their indices in ``q`` and their limits."""

    names: list[str]
    index_q: list[int]
    lo: Vec
    hi: Vec


def free_joints(robot: RobotModel) -> FreeJoints:
    names = [j for j in FREE if j in robot.joints]
    return FreeJoints(
        names,
        [robot.joints[j].index_q for j in names],
        np.array([robot.joints[j].lower for j in names]),
        np.array([robot.joints[j].upper for j in names]),
    )


def unseen_by_settling(robot: RobotModel) -> frozenset[str]:
    """The needle slides (the joints carrying the tips) where :func:`settle_needle` cannot see
    them: prismatic (they move the tips along the needle without turning them, and it reads
    the tips' directions only) and carrying neither guide. Then their values change nothing
    it computes, to the last bit; otherwise (another tree) none is left out."""
    pm = robot.model
    carry_guides: set[int] = set()
    for f in (TOP_GUIDE, BOTTOM_GUIDE):
        j = pm.frames[pm.getFrameId(f)].parentJoint
        while j:
            carry_guides.add(j)
            j = pm.parents[j]
    slides = robot.insertion_joints()
    for name in slides:
        j = pm.getJointId(name)
        if j in carry_guides or pm.joints[j].shortname() not in _PRISMATIC:
            return frozenset()
    return frozenset(slides)


def settle_needle(
    pm: pin.Model,
    d: pin.Data,
    q0: Vec,
    free_q: list[int],
    lo: Vec,
    hi: Vec,
    fids: list[int],
) -> Vec:
    """The free (passive) joints, at ``q0``'s indices ``free_q`` within ``lo``..``hi``, where a
    straight needle settles: through both guide holes, each chain's needle slide along it as
    far as the parts' play allows (a turned joint can leave the chains' planes apart by a
    few mrad; 1 mrad weighs as 0.01 mm). ``fids``: the top guide, bottom guide and both
    tips' frames."""
    x0 = np.clip(q0[free_q], lo, hi)

    # Called some 60 times a plan by the numerical derivatives: q is patched in place and
    # the cross product and the six residuals written out (np.cross and a dict per call
    # were 2/3 of it; a copy of q, a generator and np.concatenate a quarter of the rest).
    q = q0.copy()
    f_top, f_bottom, f_tip1, f_tip2 = fids
    placement = pin.updateFramePlacement

    def residual(x: Vec) -> Vec:
        q[free_q] = x
        pin.forwardKinematics(pm, d, q)
        top, bottom = placement(pm, d, f_top).translation, placement(pm, d, f_bottom).translation
        # The needle's axis, each chain.
        d1, d2 = placement(pm, d, f_tip1).rotation[:, 2], placement(pm, d, f_tip2).rotation[:, 2]
        gap = (bottom - top) * 1e3
        along = gap @ d1
        (g1, g2, g3), (a1, a2, a3), (b1, b2, b3) = gap.tolist(), d1.tolist(), d2.tolist()
        return np.array(
            (
                g1 - along * a1,
                g2 - along * a2,
                g3 - along * a3,
                (a2 * b3 - a3 * b2) * 10.0,
                (a3 * b1 - a1 * b3) * 10.0,
                (a1 * b2 - a2 * b1) * 10.0,
            )
        )

    x = gauss_newton(residual, x0, lo, hi)
    if x is None:  # a limit binds, or no convergence: the bounded solver decides
        x = least_squares(residual, x0, bounds=(lo, hi), xtol=1e-12, ftol=1e-12).x
    return np.asarray(x, dtype=np.float64)


class CompensatedPlanner:
    """``StepPlanner``'s interface, planning for ``actual`` (the identified model)."""

    def __init__(self, planner: StepPlanner, actual: RobotModel) -> None:
        self.planner = planner
        self.actual = actual
        self._data = actual.new_data()
        pm = actual.model
        self._fids = [pm.getFrameId(f) for f in (TOP_GUIDE, BOTTOM_GUIDE, TIP_1, TIP_2)]
        self._free = free_joints(actual)
        # Settled free joints by the other joints but the slides (least recently used first).
        self._unseen = unseen_by_settling(actual)
        self._settled: OrderedDict[tuple[tuple[str, float], ...], dict[str, float]] = OrderedDict()

    # ------------------------------------------------------------------ the identified model
    def _frames_mm(self, joints: dict[str, float]) -> list[Vec]:
        pm, d = self.actual.model, self._data
        pin.forwardKinematics(pm, d, self.actual.q_from_joints(joints))
        return [pin.updateFramePlacement(pm, d, f).translation * 1e3 for f in self._fids]

    def _close(self, joints: dict[str, float]) -> dict[str, float]:
        """``joints`` with the passive tilts and bottom slider where a straight needle
        settles on the identified robot: through both guide holes, each chain's needle slide
        along it as far as the parts' play allows (a turned joint can leave the chains'
        planes apart by a few mrad; 1 mrad weighs as 0.01 mm)."""
        key = tuple(sorted((n, v) for n, v in joints.items() if n not in self._unseen))
        free = self._settled.get(key)
        if free is None:
            closed = self._settle(joints)
            free = {n: closed[n] for n in self._free.names}
            self._settled[key] = free
            if len(self._settled) > SETTLED_KEPT:
                self._settled.popitem(last=False)
        else:
            self._settled.move_to_end(key)
        return {**joints, **free}

    def _settle(self, joints: dict[str, float]) -> dict[str, float]:
        f = self._free
        q = self.actual.q_from_joints(joints)
        x = settle_needle(self.actual.model, self._data, q, f.index_q, f.lo, f.hi, self._fids)
        return {**joints, **{n: float(v) for n, v in zip(f.names, x, strict=True)}}

    def guides_mm(self, joints: dict[str, float]) -> tuple[Vec, Vec]:
        """Top and bottom guide (robot frame, mm) of the identified robot at ``joints``
        (their passive joints settled: :meth:`_close`)."""
        top, bottom, _t1, _t2 = self._frames_mm(self._close(joints))
        return top, bottom

    def _correct(
        self, plan: StepPlan, guides: tuple[Vec, Vec], target: Vec, entry: Vec | None
    ) -> StepPlan:
        """The whole-step plan re-evaluated on the identified model for the real request:
        the needle settled through both guides (at ``guides``: :meth:`guides_mm` of the
        plan's joints), pushed from the top guide to where it passes the target (the needle
        slides set for that push)."""
        if not plan.reachable:
            return plan
        joints = self._close(dict(plan.joints))
        top, bottom = guides
        axis = (bottom - top) / np.linalg.norm(bottom - top)
        push_mm = float((target - top) @ axis)
        g = self.planner.ik.geo
        joints["Joint_4_1"] = g.s_ins_top * (push_mm / 1e3 - g.tip_dist_top_m)
        joints["Joint_4_2"] = g.s_ins_bot * (
            (push_mm - float(np.linalg.norm(bottom - top))) / 1e3 - g.tip_dist_bot_m
        )
        tip = top + push_mm * axis
        # The skin plane (z = 0) crossing of the held line: the depth is measured from it.
        skin = top + axis * (top[2] / -axis[2]) if axis[2] < 0 else top
        return dataclasses.replace(
            plan,
            joints=joints,
            tip_error_mm=float(np.linalg.norm(tip - target)),
            entry_deviation_mm=(
                float(np.linalg.norm(_miss_mm(entry, top, bottom))) if entry is not None else 0.0
            ),
            insertion_depth_mm=float((target - skin) @ axis),
        )

    # ------------------------------------------------------------------ requests
    def _foot_mm(self, top: Vec, bottom: Vec, p: Vec, level: bool) -> Vec:
        """Where the line through ``top`` and ``bottom`` passes ``p``: its nearest point, or
        with ``level`` its point at ``p``'s height."""
        return p - _miss_mm(p, top, bottom, level)

    def _iterate(
        self,
        plan: Callable[..., StepPlan],
        points: list[Vec],
        entry: Vec | None,
        level: bool,
        rounds: int = MAX_ROUNDS,
    ) -> StepPlan:
        """Ask the design's planner for points moved by how far the identified robot's line
        lies from the design's at the plan it gave, until the plan stops changing. A
        target-only search ranges over the robot's redundancy (a whole side's travel), so
        the model's error is taken at the plan chosen, not at the continuous solution."""
        asked = [p.copy() for p in points]
        best: StepPlan | None = None
        design = self.actual.design
        for _ in range(rounds):
            got = plan(*[_point(a) for a in asked])
            if not got.reachable:
                break
            # The identified robot's line at the plan, its needle settled.
            ours = self.guides_mm(got.joints)
            corrected = self._correct(got, ours, points[0], entry)
            if best is None or corrected.tip_error_mm < best.tip_error_mm:
                best = corrected
            # The design's line at its own plan (its passive joints are its closed form's).
            pts = design.needle_points_m(design.q_from_joints(got.joints))
            theirs = (pts[TOP_GUIDE] * 1e3, pts[BOTTOM_GUIDE] * 1e3)
            shift = [
                self._foot_mm(*ours, p, level) - self._foot_mm(*theirs, p, level) for p in points
            ]
            new = [p - d for p, d in zip(points, shift, strict=True)]
            moved = max(float(np.linalg.norm(n - a)) for n, a in zip(new, asked, strict=True))
            asked = new
            if moved < TOLERANCE_MM:
                break
        if best is None:
            return plan(*[_point(p) for p in points])  # the design planner's own reason
        return best

    def plan_line(
        self, target_mm: PointMm, entry_mm: PointMm, current: dict[str, float] | None = None
    ) -> StepPlan:
        t, e = np.asarray(target_mm, dtype=float), np.asarray(entry_mm, dtype=float)

        def design(a: PointMm, b: PointMm) -> StepPlan:
            return self.planner.plan_line(a, b, current)

        return self._iterate(design, [t, e], e, level=False)

    def plan_target(
        self, target_mm: PointMm, current: dict[str, float] | None = None, rule: str | None = None
    ) -> StepPlan:
        t = np.asarray(target_mm, dtype=float)
        first: list[StepPlan] = []

        def design(a: PointMm) -> StepPlan:
            if not first:
                first.append(self.planner.plan_target(a, current, rule))
                return first[0]
            if not first[0].reachable:
                # Asked again for the reason (_iterate, its first round unreachable): the
                # design planner's own. There is no plan to search near.
                return first[0]
            # The rule chose where along the robot's redundancy to stand; later rounds
            # prefer staying there (least motion from that choice), and a request moved by
            # the model's error (a millimetre or two) is searched near it only.
            return self.planner.plan_target_near(a, first[0], NEAR_WINDOW_STEPS)

        searched = self._iterate(design, [t], None, level=True, rounds=3)
        if not first or not first[0].reachable:
            return searched
        if searched.reachable and searched.tip_error_mm <= HOLD_LINE_ABOVE_MM:
            return searched  # what the held line could still gain costs more than it buys
        # Each choice along the redundancy has its own model error, and the search can hop
        # between near-ties without settling (within the window; searching the whole family,
        # Joint_0 over 50 steps was seen). So also hold the line the rule chose and correct
        # it as a line request (neighbouring steps only: that converges); the better of the
        # two on the identified robot is the plan.
        d = self.actual.design
        pts = d.needle_points_m(d.q_from_joints(first[0].joints))
        top, bottom = pts[TOP_GUIDE] * 1e3, pts[BOTTOM_GUIDE] * 1e3
        skin = top + (bottom - top) * (top[2] / (top[2] - bottom[2]))

        def line(a: PointMm, b: PointMm) -> StepPlan:
            return self.planner.plan_line(a, b, current)

        held = self._iterate(line, [t, skin], None, level=False)
        if not held.reachable or held.tip_error_mm >= searched.tip_error_mm:
            return searched
        return held


def _point(p: Vec) -> PointMm:
    x, y, z = (float(v) for v in p)
    if not all(math.isfinite(v) for v in (x, y, z)):
        raise ValueError("non-finite corrected request")
    return (x, y, z)
