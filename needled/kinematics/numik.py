"""Generic numerical needle-line IK on the Pinocchio model (cross-check and fallback).

Levenberg–Marquardt on all joints, joint limits enforced by projection, random restarts
inside the limits (the KDL-with-random-restarts half of TRAC-IK). It uses nothing of the
closed form, only what every needled URDF must provide: the frames ``needle_tip_1``,
``needle_tip_2``, ``top_guide``, ``bottom_guide``, insertion links whose local +z is the
needle axis (tip at −z) and the needle's collision cylinder. So it also serves designs the
closed form does not cover. Residual::

    r = [tip_1 − target, tip_2 − target, s·(n_1 × d), s·(n_2 × d)]

with ``n_i`` the needle direction of each chain, ``d`` the requested line direction and
``s`` the guide distance (makes angular and positional residuals commensurate). A
converged solution is accepted only after its own checks: URDF joint limits, insertion
depth ≤ ``max_insertion_mm``, needle length, Pinocchio FK (both tips on the target, the line
through both guides through target and entry within ``line_tolerance_mm``) and the
needle-vs-frame collision check. Inputs in mm (robot frame), joints in URDF units.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from needled.kinematics.collision import NeedleCollision
from needled.kinematics.ik import IkResult, PointMm
from needled.kinematics.model import BOTTOM_GUIDE, TIP_1, TIP_2, TOP_GUIDE, RobotModel
from needled.kinematics.settings import KinematicsConfig


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _line_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    u = (b - a) / np.linalg.norm(b - a)
    w = p - a
    return float(np.linalg.norm(w - (w @ u) * u))


class NumericalIK:
    """Damped least squares / LM with random restarts on any needled URDF."""

    def __init__(self, model: RobotModel, cfg: KinematicsConfig, seed: int | None = None) -> None:
        self.model, self.cfg = model, cfg
        pm = model.model
        self.pm = pm
        self.data = pm.createData()
        self.fids = [pm.getFrameId(f) for f in (TIP_1, TIP_2, TOP_GUIDE, BOTTOM_GUIDE)]
        self.lo = pm.lowerPositionLimit.copy()
        self.hi = pm.upperPositionLimit.copy()
        self.rng = np.random.default_rng(cfg.numeric_seed if seed is None else seed)
        p0 = model.needle_points_m(model.neutral_q(), self.data)
        self.scale = float(np.linalg.norm(p0[TOP_GUIDE] - p0[BOTTOM_GUIDE]))
        self.needle_m = model.needle_length_m()
        self.collision = NeedleCollision(model, model.insertion_joints())
        self.gdata = self.collision.new_data()
        self.tol_m = cfg.line_tolerance_mm / 1000.0

    def _residual(
        self, q: np.ndarray, t: np.ndarray, d: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        pm, data = self.pm, self.data
        pin.forwardKinematics(pm, data, q)
        rs, js = [], []
        for fid in self.fids[:2]:
            m = pin.updateFramePlacement(pm, data, fid)
            n = -m.rotation[:, 2]
            rs += [m.translation - t, self.scale * np.cross(n, d)]
            j = pin.computeFrameJacobian(pm, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
            # d(n × d)/dq = (ω × n) × d = skew(d) skew(n) ω
            js += [j[:3], self.scale * (_skew(d) @ _skew(n) @ j[3:])]
        return np.concatenate(rs), np.vstack(js)

    def _descend(self, q: np.ndarray, t: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, float]:
        lam = 1e-3
        r, j = self._residual(q, t, d)
        cost = float(r @ r)
        for _ in range(self.cfg.numeric_max_iterations):
            if cost < 1e-26:
                break
            jtj = j.T @ j
            dq = -np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-9), j.T @ r)
            qn = np.clip(q + dq, self.lo, self.hi)
            rn, jn = self._residual(qn, t, d)
            cn = float(rn @ rn)
            if cn < cost:
                q, r, j, cost = qn, rn, jn, cn
                lam = max(lam / 3.0, 1e-12)
            else:
                lam *= 4.0
                if lam > 1e8:
                    break
        return q, math.sqrt(cost)

    def _accept(
        self, q: np.ndarray, t: np.ndarray, e: np.ndarray, d: np.ndarray
    ) -> tuple[str, float]:
        """("", FK error in m) if ``q`` is a valid solution, else (why not, error)."""
        nan = float("nan")
        if np.any(q < self.lo - 1e-12) or np.any(q > self.hi + 1e-12):
            return "joint limits", nan
        depth = float(t[2] / d[2])
        if depth > self.cfg.max_insertion_mm / 1000.0 + 1e-12:
            return f"insertion depth {depth * 1e3:.3f} mm > {self.cfg.max_insertion_mm} mm", nan
        pm, data = self.pm, self.data
        pin.forwardKinematics(pm, data, q)
        t1, t2, a, b = (pin.updateFramePlacement(pm, data, f).translation.copy() for f in self.fids)
        if float(np.linalg.norm(t1 - a)) > self.needle_m + 1e-12:
            return "needle too short for this line", nan
        err = max(
            float(np.linalg.norm(t1 - t)),
            float(np.linalg.norm(t2 - t)),
            _line_dist(t, a, b),
            _line_dist(e, a, b),
        )
        if err > self.tol_m:
            return f"FK check failed by {err * 1e3:.3g} mm", err
        if self.cfg.collision_check and self.collision.check(data, self.gdata) is not None:
            return "needle collides with the frame", err
        return "", err

    def solve_line(
        self,
        target_mm: PointMm,
        entry_mm: PointMm,
        current: dict[str, float] | None = None,
    ) -> IkResult:
        """Same contract as :meth:`ClosedFormIK.solve_line`; ``current`` seeds the first try."""
        t = np.asarray(target_mm, dtype=float) * 1e-3
        e = np.asarray(entry_mm, dtype=float) * 1e-3
        d = t - e
        n = float(np.linalg.norm(d))
        if n < 1e-9:
            return IkResult(False, "target and entry point coincide: no needle line")
        if t[2] > 1e-12:
            return IkResult(False, f"target is {t[2] * 1e3:.3f} mm above the skin plane")
        d = d / n if d[2] < 0 else -d / n
        if d[2] > -1e-12:
            return IkResult(False, "needle line is parallel to the skin plane")
        last = "did not converge"
        for k in range(self.cfg.numeric_restarts + 1):
            q0 = (
                self.model.q_from_joints(current or {})
                if k == 0
                else self.rng.uniform(self.lo, self.hi)
            )
            q, res = self._descend(q0, t, d)
            if res > 1e-10:
                continue
            why, err = self._accept(q, t, e, d)
            if why:
                last = why
                continue
            joints = self.model.joints_from_q(q)
            return IkResult(
                True,
                joints=joints,
                insertion_depth_mm=float(t[2] / d[2]) * 1e3,
                tilt_rad=joints.get("Joint_2_1", float("nan")),
                branch=f"numeric#{k}",
                line_error_mm=err * 1e3,
            )
        return IkResult(False, f"numerical solver: {last}")
