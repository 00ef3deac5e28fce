"""Target-only requests: choose the needle line through a target among the reachable ones.

For a target the lines the robot can hold form a 2-parameter family: Joint_0 (``psi``) and
the tilt ``alpha`` in the plane it selects. For each Joint_0 on a grid, every limit
(side translations, passive tilts, insertion depth, needle length) bounds ``tan(alpha)`` to
an interval, computed in closed form and vectorised; the rule picks the best point:

- ``least_tilt``: the most vertical line (ties → least motion);
- ``least_motion``: the least actuated motion from the current joints (sum of moves as a
  fraction of each range; piecewise linear in ``tan(alpha)``, so its minimum is at a
  breakpoint).

The best grid point is refined continuously, then solved and verified (FK, collision) by
:class:`ClosedFormIK`; on a collision the next-best candidates are tried.
Units: target in mm (robot frame); internals in metres and radians.
"""

from __future__ import annotations

import math

import numpy as np

from needled.kinematics.ik import ClosedFormIK, IkResult, LimitViolation, PointMm

_GRID = 721
_ZOOM, _ZOOM_LEVELS = 20, 8
_MAX_COLLISION_RETRIES = 400  # ≈ 20 µs each (FK + collision)


class TargetOnlyPlanner:
    """Target-only planning on top of a :class:`ClosedFormIK`."""

    def __init__(self, ik: ClosedFormIK) -> None:
        self.ik = ik
        g = ik.geo
        self.psi_grid = np.linspace(g.lower["Joint_0"], g.upper["Joint_0"], _GRID) * g.s_rot

    def _tan_interval(self, t: tuple[float, float, float], psi: np.ndarray):  # type: ignore[no-untyped-def]
        """Feasible ``tan(alpha)`` interval per ``psi`` (arrays lo, hi) and pu, pv."""
        g, lo, hi = self.ik.geo, self.ik.geo.lower, self.ik.geo.upper
        gam = g.u_angle0_rad + psi
        c, s = np.cos(gam), np.sin(gam)
        rx, ry = t[0] - g.centre_xy_m[0], t[1] - g.centre_xy_m[1]
        pu, pv = rx * c + ry * s, ry * c - rx * s
        tz = t[2]
        a_top, a_bot = g.top_height_m - tz, g.bot_height_m - tz
        tlo = np.full_like(psi, -np.inf)
        thi = np.full_like(psi, np.inf)

        def bound(val0: np.ndarray, slope: float, sign: float, name: str) -> None:
            # joint = sign * (val0 + slope * tan) within [lo, hi]
            a = (sign * lo[name] - val0) / slope
            b = (sign * hi[name] - val0) / slope
            np.maximum(tlo, np.minimum(a, b), out=tlo)
            np.minimum(thi, np.maximum(a, b), out=thi)

        bound(pu - g.top_u0_m, a_top, 1.0, "Joint_1_1")
        bound(pu - g.bot_u0_m, a_bot, g.s_x_bot, "Joint_1_2")
        # Passive tilts: alpha = s * theta within limits.
        for name, sg in (("Joint_2_1", g.s_tilt_top), ("Joint_2_2", g.s_tilt_bot)):
            a1, a2 = sorted((sg * lo[name], sg * hi[name]))
            np.maximum(tlo, math.tan(max(a1, -1.5)), out=tlo)
            np.minimum(thi, math.tan(min(a2, 1.5)), out=thi)
        # |tan| bounds from cos(alpha) >= c_min (depth, needle length, insertion upper limits).
        c_min = 0.0
        if tz < 0:
            c_min = max(c_min, -tz / (self.ik.cfg.max_insertion_mm / 1000.0))
        c_min = max(c_min, a_top / g.needle_length_m)
        if g.s_ins_top > 0:
            c_min = max(c_min, a_top / (g.tip_dist_top_m + hi["Joint_4_1"]))
        if g.s_ins_bot > 0:
            c_min = max(c_min, a_bot / (g.tip_dist_bot_m + hi["Joint_4_2"]))
        if c_min >= 1.0 + 1e-12:
            return None, None, pu, pv
        tmax = math.sqrt(max(0.0, 1.0 / min(c_min, 1.0) ** 2 - 1.0)) if c_min > 0 else np.inf
        np.maximum(tlo, -tmax, out=tlo)
        np.minimum(thi, tmax, out=thi)
        # Middle translations depend on psi only: infeasible psi get an empty interval.
        y3 = g.s_y_top * (pv - g.top_v0_m)
        y32 = g.s_y_bot * (pv - g.bot_v0_m)
        bad = (y3 < lo["Joint_3_1"]) | (y3 > hi["Joint_3_1"])
        bad |= (y32 < lo["Joint_3_2"]) | (y32 > hi["Joint_3_2"])
        tlo[bad] = np.inf
        return tlo, thi, pu, pv

    def _costs(self, t, psi, current, rule):  # type: ignore[no-untyped-def]
        """Best tan(alpha) and its cost per psi (inf where infeasible)."""
        tlo, thi, pu, _ = self._tan_interval(t, psi)
        if tlo is None:
            return None, None
        feas = tlo <= thi
        g, cur = self.ik.geo, current or {}
        rng = self.ik.joint_range
        a_top, a_bot = g.top_height_m - t[2], g.bot_height_m - t[2]

        def motion(tan: np.ndarray) -> np.ndarray:
            x1 = pu - g.top_u0_m + a_top * tan
            x2 = g.s_x_bot * (pu - g.bot_u0_m + a_bot * tan)
            return (
                np.abs(g.s_rot * psi - cur.get("Joint_0", 0.0)) / rng["Joint_0"]
                + np.abs(x1 - cur.get("Joint_1_1", 0.0)) / rng["Joint_1_1"]
                + np.abs(x2 - cur.get("Joint_1_2", 0.0)) / rng["Joint_1_2"]
            )

        lo_c = np.where(feas, tlo, 0.0)
        hi_c = np.where(feas, thi, 0.0)
        if rule == "least_tilt":
            tan = np.clip(0.0, lo_c, hi_c)
            cost = np.abs(np.arctan(tan)) + 1e-6 * motion(tan)
        else:
            cands = [lo_c, hi_c]
            for name, u0, a, sg in (
                ("Joint_1_1", g.top_u0_m, a_top, 1.0),
                ("Joint_1_2", g.bot_u0_m, a_bot, g.s_x_bot),
            ):
                tb = (sg * cur.get(name, 0.0) - (pu - u0)) / a
                cands.append(np.clip(tb, lo_c, hi_c))
            stack = np.stack(cands)
            costs = np.stack([motion(c) for c in cands]) + 1e-6 * np.abs(np.arctan(stack))
            k = np.argmin(costs, axis=0)
            tan = stack[k, np.arange(psi.size)]
            cost = costs[k, np.arange(psi.size)]
        cost = np.where(feas, cost, np.inf)
        return tan, cost

    def solve(
        self,
        target_mm: PointMm,
        current: dict[str, float] | None = None,
        rule: str | None = None,
    ) -> IkResult:
        """Best reachable line through ``target_mm`` by ``rule`` (default from config)."""
        rule = rule or self.ik.cfg.target_only_rule
        t = (target_mm[0] * 1e-3, target_mm[1] * 1e-3, target_mm[2] * 1e-3)
        if t[2] > 1e-12:
            return IkResult(
                False,
                f"target is {t[2] * 1e3:.3f} mm above the skin plane (z must be <= 0)",
                violations=(
                    LimitViolation("target_z", t[2] * 1e3, -math.inf, 0.0, t[2] * 1e3, "mm"),
                ),
            )
        psi = self.psi_grid
        _, cost = self._costs(t, psi, current, rule)
        if cost is None or not np.isfinite(cost).any():
            return self._explain(t, current)
        order = np.argsort(cost)
        plo, phi = float(psi.min()), float(psi.max())
        step = float(psi[1] - psi[0])
        p0 = float(psi[order[0]])

        # Never worse than the grid's best: _refine starts from it and keeps it unless beaten.
        p_best, _ = self._refine(t, p0, float(cost[order[0]]), step, plo, phi, current, rule)
        tb, _ = self._costs(t, np.array([p_best]), current, rule)
        r = self._try(t, p_best, float(tb[0]), current)
        if r.reachable:
            return r
        # The optimum collides with the frame (collision is not in the intervals): scan the
        # feasible family in rule order until a collision-free line passes.
        first_reason = r.reason
        tlo, thi, _, _ = self._tan_interval(t, psi)
        feas = np.flatnonzero(tlo <= thi)
        frac = np.linspace(0.0, 1.0, 9)
        ps = np.repeat(psi[feas], frac.size)
        tans = (tlo[feas][:, None] + (thi[feas] - tlo[feas])[:, None] * frac[None, :]).ravel()
        scores = self._rule_cost(t, ps, tans, current, rule)
        for k in np.argsort(scores)[:_MAX_COLLISION_RETRIES]:
            r = self._try(t, float(ps[k]), float(tans[k]), current)
            if r.reachable:
                return r
        return IkResult(False, "no collision-free line through the target: " + first_reason)

    def _refine(
        self,
        t: tuple[float, float, float],
        p0: float,
        c0: float,
        step: float,
        plo: float,
        phi: float,
        current: dict[str, float] | None,
        rule: str,
    ) -> tuple[float, float]:
        """The grid's best ``psi`` refined within a grid step each side: a finer grid around
        the best point, zoomed ``_ZOOM`` times over ``_ZOOM_LEVELS`` levels (to ~1e-11 rad),
        each level one vectorised cost evaluation. (A bounded scalar search took ~25 calls
        of one point each, most of a target-only plan's time; the cost is piecewise smooth
        with kinks at limits, where a grid is no worse a bracket than Brent's.)"""
        best_p, best_c, half = p0, c0, step
        for _ in range(_ZOOM_LEVELS):
            ps = np.linspace(max(plo, best_p - half), min(phi, best_p + half), 2 * _ZOOM + 1)
            _, cs = self._costs(t, ps, current, rule)
            if cs is None:
                break
            k = int(np.argmin(cs))
            if cs[k] <= best_c:
                best_p, best_c = float(ps[k]), float(cs[k])
            half /= _ZOOM
        return best_p, best_c

    def _try(
        self,
        t: tuple[float, float, float],
        psi: float,
        tan: float,
        current: dict[str, float] | None,
    ) -> IkResult:
        """Solve and verify the line through ``t`` at platform angle ``psi``, tilt atan(tan)."""
        g = self.ik.geo
        gam = g.u_angle0_rad + psi
        # Downward unit direction: du/dz = tan(alpha) in the tilt plane at psi.
        cz = -1.0 / math.sqrt(1.0 + tan * tan)
        du = tan * cz
        d = (du * math.cos(gam), du * math.sin(gam), cz)
        return self.ik.solve_direction(t, d, None, {**(current or {}), "Joint_0": g.s_rot * psi})

    def _rule_cost(
        self,
        t: tuple[float, float, float],
        psi: np.ndarray,
        tan: np.ndarray,
        current: dict[str, float] | None,
        rule: str,
    ) -> np.ndarray:
        g, cur, rng = self.ik.geo, current or {}, self.ik.joint_range
        gam = g.u_angle0_rad + psi
        rx, ry = t[0] - g.centre_xy_m[0], t[1] - g.centre_xy_m[1]
        pu = rx * np.cos(gam) + ry * np.sin(gam)
        x1 = pu - g.top_u0_m + (g.top_height_m - t[2]) * tan
        x2 = g.s_x_bot * (pu - g.bot_u0_m + (g.bot_height_m - t[2]) * tan)
        motion = (
            np.abs(g.s_rot * psi - cur.get("Joint_0", 0.0)) / rng["Joint_0"]
            + np.abs(x1 - cur.get("Joint_1_1", 0.0)) / rng["Joint_1_1"]
            + np.abs(x2 - cur.get("Joint_1_2", 0.0)) / rng["Joint_1_2"]
        )
        tilt = np.abs(np.arctan(tan))
        result: np.ndarray = tilt + 1e-6 * motion if rule == "least_tilt" else motion + 1e-6 * tilt
        return result

    def _explain(self, t: tuple[float, float, float], current: dict[str, float] | None) -> IkResult:
        """Unreachable: report the least-violating vertical line's limits."""
        best: IkResult | None = None
        best_score = math.inf
        for p in self.psi_grid[::24]:
            q, depth, d_top = self.ik.branch_joints(t, (0.0, 0.0, -1.0), float(p))
            bad = self.ik.violations(q, depth, d_top)
            score = sum(v.excess for v in bad)
            if bad and score < best_score:
                best_score = score
                best = IkResult(
                    False,
                    "no reachable line through the target; nearest: "
                    + "; ".join(v.describe() for v in bad),
                    violations=tuple(bad),
                )
        return best or IkResult(False, "no reachable line through the target")
