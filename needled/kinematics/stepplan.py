"""Step-aware planning: the motors stop on whole steps only.

The continuous solution is rounded to the integer step combination that minimises the
needle-tip error, with the insertion depth left continuous (the needle is pushed by hand, so
the tip can be anywhere along the held line):

- line requests (entry + target): the 3^4 neighbours of the continuous solution;
- target-only requests: also along the redundant family. Joint_0 over
  ``step_search_window_steps`` either side of the continuous solution; for each, the middle
  motor's two steps nearest the target's cross-line coordinate, the bottom side motor over
  its whole range and the top side motor's two steps nearest the line through the target
  (a top step moves the line at the target least, as it pivots about the nearer bottom
  guide). Tip errors below ``step_tie_tolerance_mm`` count as equal; among those the
  configured rule (least tilt / least motion) decides. Of the grid (~55 000 candidates)
  only those that can rank among the verified are evaluated in full: a candidate's error
  is at least each of its two components, across the tilt plane and within it, and those
  are cheap on the grid's axes;
- a target-only request a little off an earlier plan's (a compensated planner's later
  rounds, ``plan_target_near``): the same search, Joint_0 and the bottom side motor within
  a window of that plan's counts, least motion from it.

The chosen combination is checked against every limit and by Pinocchio FK of both chains
and the collision model; the result reports the residual tip error, the deviation of the
held line from the entry point, and what naive per-joint rounding would have given.
Inputs in mm (robot frame); joint values in URDF units.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from needled.kinematics.geometry import ACTUATED
from needled.kinematics.ik import ORDER, ClosedFormIK, IkResult, PointMm
from needled.kinematics.steps import StepModel
from needled.kinematics.targetonly import TargetOnlyPlanner

# The closed form's actuated joints: one list, in geometry.py (the design family's roles).
_ACT = ACTUATED


@dataclass(frozen=True)
class StepPlan:
    """Result of step-aware planning (errors in mm, joints in URDF units)."""

    reachable: bool
    reason: str = ""
    steps: dict[int, int] = field(default_factory=dict)
    joints: dict[str, float] = field(default_factory=dict)
    tip_error_mm: float = float("nan")
    entry_deviation_mm: float = float("nan")
    naive_tip_error_mm: float = float("nan")
    insertion_depth_mm: float = float("nan")
    continuous: IkResult | None = None


#: Whole-step candidates verified by FK and collision, best first, before a plan gives up.
VERIFY_CANDIDATES = 20
# A target-only grid with at most this many line positions (Joint_0 and both side motors'
# counts) is evaluated whole; a larger one only near the target (:meth:`StepPlanner._search`).
_EVALUATED_WHOLE = 2000


def _first_by(key: Any, count: int) -> Any:
    """Positions of the ``count`` smallest of ``key``, smallest first, equal keys in their
    order in ``key`` (what a stable sort's first ``count`` are), without sorting the rest:
    everything up to the ``count``-th smallest value is kept, then only that is sorted."""
    if count <= 0 or key.size == 0:
        return np.zeros(0, dtype=np.intp)
    if key.size > count:
        kth = np.partition(key, count - 1)[count - 1]
        keep = np.flatnonzero(key <= kth)
    else:
        keep = np.arange(key.size)
    return keep[np.argsort(key[keep], kind="stable")][:count]


class StepPlanner:
    """Whole-step plans for line and target-only requests."""

    def __init__(self, ik: ClosedFormIK, steps: StepModel, target_only: TargetOnlyPlanner) -> None:
        missing = [j for j in _ACT if j not in steps.joint_channels]
        if missing:
            raise ValueError(f"no motor drives {missing}")
        self.ik, self.sm, self.to = ik, steps, target_only
        self.window = ik.cfg.step_search_window_steps
        self.tie_m = ik.cfg.step_tie_tolerance_mm / 1000.0
        self._spec = {j: steps.channels[steps.joint_channels[j][0]] for j in _ACT}
        self._data = ik.model.new_data()
        self._gdata = ik.collision.new_data()

    # ------------------------------------------------------------------ helpers
    def _val(self, joint: str, n: np.ndarray) -> np.ndarray:
        s = self._spec[joint]
        return s.sign * (n - s.zero_offset_steps) * s.step

    def _frac(self, joint: str, value: float) -> float:
        return self._spec[joint].to_steps_float(value)

    def _lim(self, joint: str) -> tuple[int, int]:
        s = self._spec[joint]
        return s.lower_steps, s.upper_steps

    def _miss(self, n: Any, t: Any) -> Any:
        """How far the needle line at the step counts ``n`` passes the target ``t`` (m):
        across the tilt plane (set by Joint_0's and the top middle motor's counts alone)
        and within it. The tip error is their hypot, so neither exceeds it: the grid search
        finds its nearest candidates from these two alone (:meth:`_search`). Each quantity at
        the shape of the counts it depends on; returned with the line's other quantities
        (:meth:`_evaluate`)."""
        g = self.ik.geo
        n0, n1, n2, n3 = n
        phi, x1 = self._val("Joint_0", n0), self._val("Joint_1_1", n1)
        x2, y3 = self._val("Joint_1_2", n2), self._val("Joint_3_1", n3)
        psi = g.s_rot * phi
        gam = g.u_angle0_rad + psi
        c, s = np.cos(gam), np.sin(gam)
        ut, ub = g.top_u0_m + x1, g.bot_u0_m + g.s_x_bot * x2
        v = g.top_v0_m + g.s_y_top * y3
        hgt = g.top_height_m - g.bot_height_m
        du = ub - ut
        ln = np.hypot(du, hgt)
        rx, ry = t[0] - g.centre_xy_m[0], t[1] - g.centre_xy_m[1]
        pu, pv = rx * c + ry * s, ry * c - rx * s
        cross = ((pu - ut) * -hgt - (t[2] - g.top_height_m) * du) / ln
        line = {"phi": phi, "x1": x1, "x2": x2, "y3": y3, "v": v, "ut": ut, "pu": pu, "du": du}
        return pv - v, cross, {**line, "ln": ln, "hgt": hgt}

    def _evaluate(self, n: Any, t: Any) -> Any:
        """Vectorised: tip error, feasibility and full joints (m, rad). (The entry's
        deviation is measured by FK, of the candidate kept: _finish.)

        The four step counts ``n`` need only broadcast together: each quantity is computed
        at the shape of the counts it depends on (the platform's angle on Joint_0's alone),
        so a grid costs its size only in the few terms that need every count."""
        g, lo, hi = self.ik.geo, self.ik.geo.lower, self.ik.geo.upper
        across, cross, line = self._miss(n, t)
        ut, du, ln, hgt = line["ut"], line["du"], line["ln"], line["hgt"]
        err = np.hypot(across, cross)
        along = ((line["pu"] - ut) * du + (t[2] - g.top_height_m) * -hgt) / ln
        alpha = np.arctan2(-du, hgt)
        depth = along - g.top_height_m * ln / hgt
        # Each joint at the shape of the counts it depends on (equal-length counts: all
        # one length); ``ok`` broadcasts them together.
        q = {
            "Joint_0": line["phi"],
            "Joint_1_1": line["x1"],
            "Joint_2_1": g.s_tilt_top * alpha,
            "Joint_3_1": line["y3"],
            "Joint_4_1": g.s_ins_top * (along - g.tip_dist_top_m),
            "Joint_1_2": line["x2"],
            "Joint_2_2": g.s_tilt_bot * alpha,
            "Joint_3_2": g.s_y_bot * (line["v"] - g.bot_v0_m),
            "Joint_4_2": g.s_ins_bot * (along - ln - g.tip_dist_bot_m),
        }
        masks = [(depth <= self.ik.max_depth_m + 1e-12) & (along <= g.needle_length_m)]
        masks += [(val >= lo[name] - 1e-12) & (val <= hi[name] + 1e-12) for name, val in q.items()]
        # Smallest first: on a grid only the last few take its full size.
        masks.sort(key=np.size)
        ok = masks[0]
        for m in masks[1:]:
            ok = ok & m
        return err, ok, q, depth, alpha

    def _finish(
        self,
        order: Any,
        err: Any,
        q: Any,
        depth: Any,
        n: Any,
        t: Any,
        e: Any,
        cont: IkResult,
        naive: float,
    ) -> StepPlan:
        """Verify candidates in ``order`` by FK (+ collision); first that passes wins."""
        pm, data = self.ik.model.model, self._data
        fids = self.ik.frame_ids
        for k in order[:VERIFY_CANDIDATES]:
            joints = {name: float(q[name][k]) for name in ORDER}
            qv = self.ik.model.q_from_joints(joints)
            pin.forwardKinematics(pm, data, qv)
            a, b, t1, t2 = (pin.updateFramePlacement(pm, data, f).translation.copy() for f in fids)
            tip_err = float(np.linalg.norm(t1 - np.asarray(t)))
            chains = float(np.linalg.norm(t1 - t2))
            if chains > self.ik.tol_m or abs(tip_err - float(err[k])) > self.ik.tol_m:
                continue  # FK disagrees with the closed form: never report it
            if self.ik.cfg.collision_check and self.ik.collision.check(data, self._gdata):
                continue
            entry_dev = 0.0
            if e is not None:
                u = (b - a) / np.linalg.norm(b - a)
                w = np.asarray(e) - a
                entry_dev = float(np.linalg.norm(w - (w @ u) * u))
            steps = self.sm.joints_to_steps({j: joints[j] for j in _ACT})
            # The searched channel of each joint gets its exact grid index (not re-rounded);
            # the other channel of a decoupled pair has its own zero, so it keeps its own
            # nearest count of the same joint value from joints_to_steps.
            for j, nj in zip(_ACT, n, strict=True):
                steps[self.sm.joint_channels[j][0]] = int(nj[k])
            return StepPlan(
                True,
                steps=steps,
                joints=joints,
                tip_error_mm=tip_err * 1e3,
                entry_deviation_mm=entry_dev * 1e3,
                naive_tip_error_mm=naive,
                insertion_depth_mm=float(depth[k]) * 1e3,
                continuous=cont,
            )
        return StepPlan(
            False,
            "no whole-step combination passes limits, FK and collision",
            continuous=cont,
            naive_tip_error_mm=naive,
        )

    def _naive(self, cont: IkResult, t: Any) -> float:
        n = [np.array([float(round(self._frac(j, cont.joints[j])))]) for j in _ACT]
        across, cross, _ = self._miss(n, t)  # the tip error only (_evaluate's, less the rest)
        return float(np.hypot(across, cross)[0]) * 1e3

    # ------------------------------------------------------------------ requests
    def plan_line(
        self,
        target_mm: PointMm,
        entry_mm: PointMm,
        current: dict[str, float] | None = None,
    ) -> StepPlan:
        """Whole steps for the needle line entry → target (both mm, robot frame)."""
        cont = self.ik.solve_line(target_mm, entry_mm, current)
        if not cont.reachable:
            return StepPlan(False, cont.reason, continuous=cont)
        t = tuple(x * 1e-3 for x in target_mm)
        e = tuple(x * 1e-3 for x in entry_mm)
        axes = [self._axis(j, round(self._frac(j, cont.joints[j])), 1) for j in _ACT]
        n = [a.ravel() for a in np.meshgrid(*axes, indexing="ij")]
        err, ok, q, depth, _ = self._evaluate(n, t)
        score = np.where(ok, err, np.inf)
        ranked = np.argsort(score)
        order = ranked[np.isfinite(score[ranked])][:VERIFY_CANDIDATES].tolist()
        return self._finish(order, err, q, depth, n, t, e, cont, self._naive(cont, t))

    def plan_target(
        self,
        target_mm: PointMm,
        current: dict[str, float] | None = None,
        rule: str | None = None,
    ) -> StepPlan:
        """Whole steps for a target-only request: the redundant family is searched too."""
        rule = rule or self.ik.cfg.target_only_rule
        cont = self.to.solve(target_mm, current, rule)
        if not cont.reachable:
            return StepPlan(False, cont.reason, continuous=cont)
        t = tuple(x * 1e-3 for x in target_mm)
        c0 = round(self._frac("Joint_0", cont.joints["Joint_0"]))
        lo2, hi2 = self._lim("Joint_1_2")
        return self._search(
            t,
            self._skin_entry(cont.joints, t),
            self._axis("Joint_0", c0, self.window),
            np.arange(lo2, hi2 + 1, dtype=float),
            current,
            rule,
            cont,
        )

    def plan_target_near(self, target_mm: PointMm, near: StepPlan, window_steps: int) -> StepPlan:
        """A target-only plan for a request a little off ``near``'s (a compensated
        planner's later rounds): whole steps within ``window_steps`` of ``near``'s on Joint_0
        and the bottom side motor (the searched axes; the other two are set by the line, as
        in :meth:`plan_target`), least motion from ``near``. No continuous solution is
        solved again: the plan keeps ``near``'s and its naive rounding. Where no whole-step
        combination there passes, the whole family is searched, least motion from ``near``."""
        if not near.reachable or near.continuous is None:
            raise ValueError("plan_target_near needs a reachable plan to start from")
        t = tuple(x * 1e-3 for x in target_mm)
        ch = self.sm.joint_channels
        got = self._search(
            t,
            self._skin_entry(near.joints, t),
            self._axis("Joint_0", near.steps[ch["Joint_0"][0]], window_steps),
            self._axis("Joint_1_2", near.steps[ch["Joint_1_2"][0]], window_steps),
            near.joints,
            "least_motion",
            near.continuous,
        )
        return got if got.reachable else self.plan_target(target_mm, near.joints, "least_motion")

    def _axis(self, joint: str, centre: int, half: int) -> Any:
        """The step counts within ``half`` of ``centre`` inside ``joint``'s limits."""
        lo, hi = self._lim(joint)
        return np.arange(max(lo, centre - half), min(hi, centre + half) + 1, dtype=float)

    def _skin_entry(self, joints: dict[str, float], t: Any) -> Any:
        """Entry reference of a target-only line: where the line through the top guide at
        ``joints`` and the target crosses the skin (the target itself at or above it)."""
        a = self.ik.model.needle_points_m(self.ik.model.q_from_joints(joints))
        top, tip = a["top_guide"], np.asarray(t)
        return tuple(top + (tip - top) * (top[2] / (top[2] - tip[2]))) if tip[2] < 0 else t

    def _search(
        self,
        t: Any,
        e: Any,
        n0: Any,
        k2: Any,
        current: dict[str, float] | None,
        rule: str,
        cont: IkResult,
    ) -> StepPlan:
        """The target-only grid: Joint_0's counts ``n0`` and the bottom side motor's ``k2``,
        each with the two middle and the two top side counts nearest the line through the
        target; ranked by tip error and the rule, best verified (see the module's note). The
        naive error reported is ``cont``'s rounding's at ``t``."""
        g = self.ik.geo
        psi = g.s_rot * self._val("Joint_0", n0)
        gam = g.u_angle0_rad + psi
        c, s = np.cos(gam), np.sin(gam)
        rx, ry = t[0] - g.centre_xy_m[0], t[1] - g.centre_xy_m[1]
        pu, pv = rx * c + ry * s, ry * c - rx * s
        n3f = self._spec["Joint_3_1"].to_steps_float(g.s_y_top * (pv - g.top_v0_m))
        a_top, a_bot = g.top_height_m - t[2], g.bot_height_m - t[2]
        # Broadcast: (n0, n3 choice, n2 over its range, n1 choice). The bottom side motor is
        # enumerated and the top one rounded, because a top-side step moves the line at the
        # target less (it pivots about the nearer bottom guide).
        N0 = n0[:, None, None, None]
        N3 = np.floor(n3f)[:, None, None, None] + np.array([0.0, 1.0])[None, :, None, None]
        N2 = k2[None, None, :, None]
        ub = g.bot_u0_m + g.s_x_bot * self._val("Joint_1_2", N2)
        pu4 = pu[:, None, None, None]
        ut = pu4 + (ub - pu4) * a_top / a_bot  # top guide of the line through the target
        N1 = np.floor(self._spec["Joint_1_1"].to_steps_float(ut - g.top_u0_m)) + np.array(
            [0.0, 1.0]
        )
        shape = np.broadcast_shapes(N0.shape, N3.shape, N1.shape, N2.shape)
        grid = (N0, N1, N2, N3)
        # A candidate misses the target by at least its miss across the tilt plane and its
        # miss within it; both are computed on the grid's axes. Only the candidates within
        # ``radius`` of the target by both are evaluated, and ``radius`` grows until those
        # hold every candidate the ranking below can pick.
        across, cross, _ = self._miss(grid, t)
        lb_across, lb_in = np.abs(across), np.abs(cross)
        everything = max(float(lb_across.max()), float(lb_in.max()))
        # A small grid (a later round's, near an earlier plan) is evaluated whole at once:
        # each evaluation costs ~0.1 ms however few its candidates.
        radius = self.tie_m + 1e-12 if cross.size > _EVALUATED_WHOLE else everything
        while True:
            # The margin: hypot(a, b) >= max(|a|, |b|) holds exactly under faithful rounding.
            r = radius * (1.0 + 1e-9)
            cand = np.flatnonzero((lb_across <= r) & (lb_in <= r))  # in the grid's order
            at = np.unravel_index(cand, shape)
            n = [np.broadcast_to(x, shape)[at] for x in grid]
            err, ok, q, depth, alpha = self._evaluate(n, t)
            for j, nj in zip(_ACT, n, strict=True):
                lo, hi = self._lim(j)
                ok = ok & (nj >= lo) & (nj <= hi)
            err_ok = err[ok]
            fits = int(np.count_nonzero(err_ok <= radius))
            if fits or radius >= everything:
                best = float(err_ok.min()) if err_ok.size else np.inf
                tie = max(best, self.tie_m) + 1e-12
                # Every candidate tied with the best is here, and enough of the rest to rank
                # (each within ``radius``: every candidate not here misses by more).
                if radius >= everything or (tie <= radius and fits >= VERIFY_CANDIDATES):
                    break
            radius *= 4.0
        if not err_ok.size:
            return StepPlan(False, "no whole-step combination within limits", continuous=cont)
        keep = np.flatnonzero(ok)
        tied = err_ok <= tie
        # Tied candidates by rule preference first, then the rest by tip error. Only the
        # first VERIFY_CANDIDATES are ever verified: only those are ranked (walking every
        # candidate in Python took 33 of a target-only plan's 52 ms; sorting them all, 3 of
        # the 11 left).
        k_tied = np.flatnonzero(tied)
        at_tied = keep[k_tied]
        if rule == "least_tilt":
            pref = np.abs(alpha[at_tied])
        else:
            cur = current or {}
            pref = sum(abs(q[j][at_tied] - cur.get(j, 0.0)) / self.ik.joint_range[j] for j in _ACT)
        first = k_tied[_first_by(pref, VERIFY_CANDIDATES)]
        k_rest = np.flatnonzero(~tied)
        rest = k_rest[_first_by(err_ok[k_rest], VERIFY_CANDIDATES - len(first))]
        # The candidates to verify, best first.
        pick = keep[np.concatenate([first, rest])]
        picked = {name: v[pick] for name, v in q.items()}
        order = list(range(len(pick)))
        return self._finish(
            order,
            err[pick],
            picked,
            depth[pick],
            [x[pick] for x in n],
            t,
            e,
            cont,
            self._naive(cont, t),
        )
