"""Closed-form needle-line IK for the two-chain robot, verified by Pinocchio FK.

Inputs and outputs: points in the robot frame in millimetres; joint values in URDF units
(m, rad). A needle line (entry → target) fixes Joint_0 up to π: the line must lie in the
plane swept by the tilt (normal to the tilt axis), so Joint_0 = direction azimuth or that
+π (both branches are evaluated, the in-limit one with least motion wins; a vertical line
keeps the current Joint_0). The guides are where the line crosses their heights, which
gives both side translations and the middle translation; the insertion joints follow from
the tip = target.

Every returned solution has passed Pinocchio FK of both chains: both tips at the target
and the line through the two guides passing through target (and entry) within
``line_tolerance_mm``. The hot path uses floats and ``math`` only; all constants are taken
from :class:`NeedleGeometry` at construction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from needled.kinematics.collision import Contact, NeedleCollision
from needled.kinematics.geometry import ACTUATED, NeedleGeometry, derive_geometry
from needled.kinematics.model import BOTTOM_GUIDE, TIP_1, TIP_2, TOP_GUIDE, RobotModel
from needled.kinematics.settings import KinematicsConfig

#: A point in the robot frame in mm: any 3-sequence of floats or a numpy array.
PointMm = Sequence[float] | np.ndarray
_TWO_PI = 2.0 * math.pi
_LIMIT_TOL = 1e-12  # joint limit slack (URDF units): absorbs float noise at the limit
ORDER = (
    "Joint_0",
    "Joint_1_1",
    "Joint_2_1",
    "Joint_3_1",
    "Joint_4_1",
    "Joint_1_2",
    "Joint_2_2",
    "Joint_3_2",
    "Joint_4_2",
)


@dataclass(frozen=True)
class LimitViolation:
    """Which limit a candidate broke and by how much (``unit`` is "mm" or "rad")."""

    name: str
    value: float
    lower: float
    upper: float
    excess: float
    unit: str

    def describe(self) -> str:
        return (
            f"{self.name} = {self.value:.4g} {self.unit} outside [{self.lower:.4g}, "
            f"{self.upper:.4g}] by {self.excess:.4g} {self.unit}"
        )


@dataclass(frozen=True)
class IkResult:
    """Answer of a solver. ``joints`` holds all nine joints (URDF units) when computed."""

    reachable: bool
    reason: str = ""
    joints: dict[str, float] = field(default_factory=dict)
    insertion_depth_mm: float = float("nan")
    tilt_rad: float = float("nan")
    branch: str = ""
    line_error_mm: float = float("nan")
    violations: tuple[LimitViolation, ...] = ()

    @property
    def actuated(self) -> dict[str, float]:
        return {n: self.joints[n] for n in ACTUATED if n in self.joints}

    @classmethod
    def solved(
        cls,
        joints: dict[str, float],
        insertion_depth_mm: float,
        tilt_rad: float,
        branch: str,
        line_error_mm: float,
    ) -> IkResult:
        """A reachable answer for the hot path: the same frozen object, filled without the
        generated ``__init__``'s one ``object.__setattr__`` per field (1.8 -> 0.6 us)."""
        r = object.__new__(cls)
        r.__dict__.update(
            reachable=True,
            reason="",
            joints=joints,
            insertion_depth_mm=insertion_depth_mm,
            tilt_rad=tilt_rad,
            branch=branch,
            line_error_mm=line_error_mm,
            violations=(),
        )
        return r


def _wrap(a: float) -> float:
    a = math.fmod(a + math.pi, _TWO_PI)
    if a <= 0.0:
        a += _TWO_PI
    return a - math.pi


def _line_dist2(px, py, pz, ax, ay, az, bx, by, bz) -> float:  # type: ignore[no-untyped-def]
    """Squared distance (m²) from p to the line through a and b."""
    ux, uy, uz = bx - ax, by - ay, bz - az
    wx, wy, wz = px - ax, py - ay, pz - az
    cx, cy, cz = wy * uz - wz * uy, wz * ux - wx * uz, wx * uy - wy * ux
    return (cx * cx + cy * cy + cz * cz) / (ux * ux + uy * uy + uz * uz)


class ClosedFormIK:
    """Closed-form solver; construct once per model (derives geometry, allocates buffers)."""

    def __init__(self, model: RobotModel, cfg: KinematicsConfig) -> None:
        self.model = model
        self.cfg = cfg
        self.geo: NeedleGeometry = derive_geometry(model)
        g = self.geo
        self._lo = [g.lower[n] for n in ORDER]
        self._hi = [g.upper[n] for n in ORDER]
        self.joint_range = {n: g.upper[n] - g.lower[n] for n in ACTUATED}
        pm = model.model
        self._idx = [model.joints[n].index_q for n in ORDER]
        self.frame_ids = [pm.getFrameId(f) for f in (TOP_GUIDE, BOTTOM_GUIDE, TIP_1, TIP_2)]
        self._data = model.new_data()
        self._q = np.zeros(pm.nq)
        self._identity_order = self._idx == list(range(pm.nq))
        self._bounds = list(zip(self._lo, self._hi, strict=True))
        # The hot path reads its constants from one tuple (a frozen dataclass's attributes
        # cost ~40 ns a read, ~20 reads a branch) and limits with the slack already applied.
        self._consts = (
            g.u_angle0_rad,
            g.centre_xy_m[0],
            g.centre_xy_m[1],
            g.top_height_m,
            g.bot_height_m,
            g.s_rot,
            g.top_u0_m,
            g.s_tilt_top,
            g.s_y_top,
            g.top_v0_m,
            g.s_ins_top,
            g.tip_dist_top_m,
            g.s_x_bot,
            g.bot_u0_m,
            g.s_tilt_bot,
            g.s_y_bot,
            g.bot_v0_m,
            g.s_ins_bot,
            g.tip_dist_bot_m,
        )
        self._lo_tol = tuple(v - _LIMIT_TOL for v in self._lo)
        self._hi_tol = tuple(v + _LIMIT_TOL for v in self._hi)
        self.tol_m = cfg.line_tolerance_mm / 1000.0
        self.max_depth_m = cfg.max_insertion_mm / 1000.0
        self._needle_m = self.geo.needle_length_m
        self.collision = NeedleCollision(model, model.insertion_joints())
        self._revolute = [model.joints[n].kind == "revolute" for n in ORDER]
        self._gdata = self.collision.new_data()

    # ----------------------------------------------------------------- core maths
    def branch_joints(
        self, t: tuple[float, float, float], d: tuple[float, float, float], psi: float
    ) -> tuple[list[float], float, float]:
        """Joint values (ORDER) of the line through target ``t`` (m) with unit downward
        direction ``d`` at platform angle ``psi``; also the depth and top-guide distance (m).
        Assumes ``d`` lies in the tilt plane at ``psi`` (the caller chose ``psi`` so)."""
        u0, cx, cy, h_top, h_bot, s_rot, top_u0, s_tilt_top, s_y_top, top_v0 = self._consts[:10]
        s_ins_top, tip_top, s_x_bot, bot_u0, s_tilt_bot, s_y_bot, bot_v0, s_ins_bot, tip_bot = (
            self._consts[10:]
        )
        gam = u0 + psi
        c, s = math.cos(gam), math.sin(gam)
        rx, ry = t[0] - cx, t[1] - cy
        pu, pv = rx * c + ry * s, ry * c - rx * s
        du, dz = d[0] * c + d[1] * s, d[2]
        alpha = math.atan2(-du, -dz)
        k = du / dz
        tz = t[2]
        d_top = (h_top - tz) / -dz
        d_bot = (h_bot - tz) / -dz
        q = [
            s_rot * psi,
            pu + (h_top - tz) * k - top_u0,
            s_tilt_top * alpha,
            s_y_top * (pv - top_v0),
            s_ins_top * (d_top - tip_top),
            s_x_bot * (pu + (h_bot - tz) * k - bot_u0),
            s_tilt_bot * alpha,
            s_y_bot * (pv - bot_v0),
            s_ins_bot * (d_bot - tip_bot),
        ]
        return q, tz / dz, d_top

    def within_limits(self, q: list[float], depth_m: float, d_top_m: float) -> bool:
        """Fast form of ``not violations(...)`` for the hot path (unrolled: a generator over
        nine joints cost more than the branch's maths)."""
        if depth_m > self.max_depth_m + _LIMIT_TOL or d_top_m > self._needle_m + _LIMIT_TOL:
            return False
        lo, hi = self._lo_tol, self._hi_tol
        return (
            lo[0] <= q[0] <= hi[0]
            and lo[1] <= q[1] <= hi[1]
            and lo[2] <= q[2] <= hi[2]
            and lo[3] <= q[3] <= hi[3]
            and lo[4] <= q[4] <= hi[4]
            and lo[5] <= q[5] <= hi[5]
            and lo[6] <= q[6] <= hi[6]
            and lo[7] <= q[7] <= hi[7]
            and lo[8] <= q[8] <= hi[8]
        )

    def violations(self, q: list[float], depth_m: float, d_top_m: float) -> list[LimitViolation]:
        """Every limit broken by a candidate: joints, insertion depth, needle length."""
        out = []
        for i, (v, (lo, hi)) in enumerate(zip(q, self._bounds, strict=True)):
            if lo - _LIMIT_TOL <= v <= hi + _LIMIT_TOL:
                continue
            rev = self._revolute[i]
            k = 1.0 if rev else 1000.0
            ex = (lo - v) if v < lo else (v - hi)
            out.append(
                LimitViolation(ORDER[i], v * k, lo * k, hi * k, ex * k, "rad" if rev else "mm")
            )
        if depth_m > self.max_depth_m + _LIMIT_TOL:
            out.append(
                LimitViolation(
                    "insertion_depth",
                    depth_m * 1e3,
                    0.0,
                    self.cfg.max_insertion_mm,
                    (depth_m - self.max_depth_m) * 1e3,
                    "mm",
                )
            )
        nl = self.geo.needle_length_m
        if d_top_m > nl + _LIMIT_TOL:
            out.append(
                LimitViolation(
                    "needle_length", d_top_m * 1e3, 0.0, nl * 1e3, (d_top_m - nl) * 1e3, "mm"
                )
            )
        return out

    def motion_cost(self, q: list[float], current: dict[str, float] | None) -> float:
        """Sum of actuated joint moves, each as a fraction of its range."""
        if not current:
            current = {}
        r = self.joint_range
        return (
            abs(q[0] - current.get("Joint_0", 0.0)) / r["Joint_0"]
            + abs(q[1] - current.get("Joint_1_1", 0.0)) / r["Joint_1_1"]
            + abs(q[3] - current.get("Joint_3_1", 0.0)) / r["Joint_3_1"]
            + abs(q[5] - current.get("Joint_1_2", 0.0)) / r["Joint_1_2"]
        )

    def verify(
        self,
        q: list[float],
        t: tuple[float, float, float],
        e: tuple[float, float, float] | None,
    ) -> float:
        """Pinocchio FK of both chains; worst of tip–target distances and line–target /
        line–entry distances (m). FK is left in the scratch data for the collision check."""
        if self._identity_order:
            qv = np.array(q)
        else:
            qv = self._q
            for i, v in zip(self._idx, q, strict=True):
                qv[i] = v
        pm, data, ufp, f = self.model.model, self._data, pin.updateFramePlacement, self.frame_ids
        pin.forwardKinematics(pm, data, qv)
        a = ufp(pm, data, f[0]).translation.tolist()
        b = ufp(pm, data, f[1]).translation.tolist()
        t1 = ufp(pm, data, f[2]).translation.tolist()
        t2 = ufp(pm, data, f[3]).translation.tolist()
        tx, ty, tz = t
        err2 = max(
            (t1[0] - tx) ** 2 + (t1[1] - ty) ** 2 + (t1[2] - tz) ** 2,
            (t2[0] - tx) ** 2 + (t2[1] - ty) ** 2 + (t2[2] - tz) ** 2,
            _line_dist2(tx, ty, tz, *a, *b),
        )
        if e is not None:
            err2 = max(err2, _line_dist2(e[0], e[1], e[2], *a, *b))
        return math.sqrt(err2)

    def last_contact(self) -> Contact | None:
        """Needle/frame contact of the configuration of the last :meth:`verify` call."""
        return self.collision.check(self._data, self._gdata)

    # ----------------------------------------------------------------- requests
    def solve_line(
        self,
        target_mm: PointMm,
        entry_mm: PointMm,
        current: dict[str, float] | None = None,
        check_collision: bool | None = None,
    ) -> IkResult:
        """Needle line through ``entry_mm`` and ``target_mm`` (robot frame, mm)."""
        t = (float(target_mm[0]) * 1e-3, float(target_mm[1]) * 1e-3, float(target_mm[2]) * 1e-3)
        e = (float(entry_mm[0]) * 1e-3, float(entry_mm[1]) * 1e-3, float(entry_mm[2]) * 1e-3)
        dx, dy, dz = t[0] - e[0], t[1] - e[1], t[2] - e[2]
        n = math.sqrt(dx * dx + dy * dy + dz * dz)
        if n < 1e-9:
            return IkResult(False, "target and entry point coincide: no needle line")
        if t[2] > _LIMIT_TOL:
            return IkResult(
                False,
                f"target is {t[2] * 1e3:.3f} mm above the skin plane (z must be <= 0)",
                violations=(
                    LimitViolation("target_z", t[2] * 1e3, -math.inf, 0.0, t[2] * 1e3, "mm"),
                ),
            )
        if dz > 0.0:  # entry given below the target: same line, needle points down
            dx, dy, dz = -dx, -dy, -dz
        if dz > -1e-12 * n:
            return IkResult(False, "needle line is parallel to the skin plane")
        d = (dx / n, dy / n, dz / n)
        return self.solve_direction(t, d, e, current, check_collision)

    def solve_direction(
        self,
        t: tuple[float, float, float],
        d: tuple[float, float, float],
        e: tuple[float, float, float] | None,
        current: dict[str, float] | None,
        check_collision: bool | None = None,
    ) -> IkResult:
        """Line through ``t`` (m) with unit downward ``d``; ``e`` optional point to verify."""
        h = math.hypot(d[0], d[1])
        cur0 = (current or {}).get("Joint_0", 0.0)
        if h < 1e-12:
            cands = [("vertical", self.geo.s_rot * cur0)]
        else:
            psi = _wrap(math.atan2(d[1], d[0]) - self.geo.u_angle0_rad)
            cands = [("A", psi), ("B", _wrap(psi + math.pi))]
        ok: list[tuple[float, str, list[float], float]] = []
        rejected: list[float] = []
        lo0, hi0 = self._bounds[0]
        for name, psi in cands:
            phi = self.geo.s_rot * psi
            if not lo0 - _LIMIT_TOL <= phi <= hi0 + _LIMIT_TOL:
                rejected.append(psi)  # Joint_0 out of range: skip the rest of the branch
                continue
            q, depth, d_top = self.branch_joints(t, d, psi)
            if self.within_limits(q, depth, d_top):
                ok.append((0.0, name, q, depth))
            else:
                rejected.append(psi)
        if not ok:
            # Slow path only for refusals: name every broken limit of the closest branch.
            found = [self.violations(*self.branch_joints(t, d, psi)) for psi in rejected]
            viol = tuple(
                min(
                    found, key=lambda b: sum(v.excess / (1e3 if v.unit == "mm" else 1.0) for v in b)
                )
            )
            return IkResult(False, "; ".join(v.describe() for v in viol), violations=viol)
        if len(ok) > 1:
            ok = [(self.motion_cost(q, current), n, q, dp) for _, n, q, dp in ok]
        ok.sort(key=lambda c: c[0])
        check = self.cfg.collision_check if check_collision is None else check_collision
        reasons = []
        for _, name, q, depth in ok:
            err = self.verify(q, t, e)
            if err > self.tol_m:
                reasons.append(f"branch {name}: FK check failed by {err * 1e3:.3g} mm")
                continue
            if check:
                hit = self.last_contact()
                if hit is not None:
                    reasons.append(
                        f"branch {name}: needle collides with {hit.other} "
                        f"(penetration {hit.penetration_mm:.3f} mm)"
                    )
                    continue
            return IkResult.solved(
                dict(zip(ORDER, q, strict=True)), depth * 1e3, q[2], name, err * 1e3
            )
        return IkResult(False, "; ".join(reasons))
