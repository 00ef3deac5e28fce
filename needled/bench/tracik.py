"""TRAC-IK (the thesis's solver, ``pytracik``) on the bench IK's requests, judged by our FK.

The thesis gave TRAC-IK one pose and two end effectors: the needle's pose at the target,
solved once on the chain base_link → needle_tip_1 and once on base_link → needle_tip_2. So
does this row: each request's pose of each tip comes from Pinocchio FK of the in-limit joints
the request was drawn from, the seed is zero, and a request's time is both chains' calls.

A TRAC-IK answer counts as a success only if our own check passes it: both statuses
positive, every joint inside its URDF limit, and Pinocchio FK of the combined joints (the
robot has one Joint_0: chain 1's) puts both tips on the target and the line through the two
guides through the target and the entry, all within ``SUCCESS_TOLERANCE_MM``. TRAC-IK's
epsilon (1e-5) bounds each chain's twist error, i.e. ~0.01 mm at the tip, and the line's
distance at the entry, ~60 mm up the needle, magnifies its angular part: at 0.01 mm 3-4 % of
its converged answers failed for precision alone (and a 1e-6 rad disagreement on Joint_0),
so the check is 0.05 mm, still under a tenth of a motor step. Our solver's answers are judged
by the same function.
"""

from __future__ import annotations

import importlib
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from needled.kinematics.model import BOTTOM_GUIDE, TIP_1, TIP_2, TOP_GUIDE, RobotModel

#: The chains as the thesis split them; joint order is KDL's (base to tip).
CHAINS: dict[str, tuple[str, tuple[str, ...]]] = {
    TIP_1: ("base_link", ("Joint_0", "Joint_1_1", "Joint_2_1", "Joint_3_1", "Joint_4_1")),
    TIP_2: ("base_link", ("Joint_0", "Joint_1_2", "Joint_2_2", "Joint_3_2", "Joint_4_2")),
}
SOLVE_TYPES = ("speed", "distance")
SUCCESS_TOLERANCE_MM = 0.05


@dataclass(frozen=True)
class PoseRequest:
    """One request: the line (m) and each tip's pose as (x, y, z, qx, qy, qz, qw)."""

    entry_m: np.ndarray
    target_m: np.ndarray
    poses: dict[str, tuple[float, ...]]


def pose_requests(
    model: RobotModel, qs: list[np.ndarray], lines_mm: list[tuple[np.ndarray, np.ndarray]]
) -> list[PoseRequest]:
    """Each tip's FK pose at each request's joints ``qs``, with its (entry, target) in mm."""
    pm, data = model.model, model.new_data()
    fids = {f: pm.getFrameId(f) for f in CHAINS}
    out = []
    for q, (e, t) in zip(qs, lines_mm, strict=True):
        pin.framesForwardKinematics(pm, data, q)
        poses = {}
        for f, fid in fids.items():
            m = data.oMf[fid]
            quat = pin.Quaternion(m.rotation)
            poses[f] = (*m.translation.tolist(), quat.x, quat.y, quat.z, quat.w)
        out.append(PoseRequest(np.asarray(e) * 1e-3, np.asarray(t) * 1e-3, poses))
    return out


def _line_dist_m(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    u = b - a
    return float(np.linalg.norm(np.cross(p - a, u)) / np.linalg.norm(u))


def check_solution(
    model: RobotModel, joints: dict[str, float], req: PoseRequest, tolerance_mm: float
) -> str:
    """Empty when the joints solve the request (limits, both tips, the line); else why not."""
    for name, info in model.joints.items():
        v = joints.get(name, 0.0)
        if not (math.isfinite(v) and info.lower - 1e-9 <= v <= info.upper + 1e-9):
            return f"{name} outside its limits ({v:.6g})"
    p = model.needle_points_m(model.q_from_joints(joints))
    tol_m = tolerance_mm * 1e-3
    worst = max(
        float(np.linalg.norm(p[TIP_1] - req.target_m)),
        float(np.linalg.norm(p[TIP_2] - req.target_m)),
        _line_dist_m(req.target_m, p[TOP_GUIDE], p[BOTTOM_GUIDE]),
        _line_dist_m(req.entry_m, p[TOP_GUIDE], p[BOTTOM_GUIDE]),
    )
    if worst > tol_m:
        return f"FK misses the line ({worst * 1e3:.3g} mm)"
    return ""


def load_pytracik() -> tuple[Any, str]:
    """The module, or None and why it could not be imported."""
    try:
        return importlib.import_module("pytracik"), ""
    except ImportError as exc:  # the row is reported missing, never faked
        return None, f"pytracik not importable: {exc}"


def trac_ik_rows(
    model: RobotModel,
    reqs: list[PoseRequest],
    timeout_s: float = 0.005,
    epsilon: float = 1e-5,
) -> dict[str, Any]:
    """``{"speed": {...}, "distance": {...}}`` on ``reqs``, or ``{"missing": reason}``."""
    tracik, why = load_pytracik()
    if tracik is None:
        return {"missing": why}
    urdf = model.urdf_path.read_text()
    kinds = {"speed": tracik.SolveType.Speed, "distance": tracik.SolveType.Distance}
    tol_mm = SUCCESS_TOLERANCE_MM
    out: dict[str, Any] = {}
    for kind in SOLVE_TYPES:
        solvers = {
            f: tracik.TRAC_IK(base, f, urdf, timeout_s, epsilon, kinds[kind])
            for f, (base, _) in CHAINS.items()
        }
        seeds = {f: np.zeros(len(names)) for f, (_, names) in CHAINS.items()}
        for r in reqs[: min(50, len(reqs))]:  # warm-up
            for f, s in solvers.items():
                tracik.ik(s, seeds[f], *r.poses[f])
        ns: list[int] = []
        answers: list[dict[str, Any]] = []
        for r in reqs:  # timed alone: judging in between would cool the caches of both
            ans = {}
            t0 = time.perf_counter_ns()
            for f, s in solvers.items():
                ans[f] = tracik.ik(s, seeds[f], *r.poses[f])
            ns.append(time.perf_counter_ns() - t0)
            answers.append(ans)
        ok = converged = 0
        failures: dict[str, int] = {}
        for ans, r in zip(answers, reqs, strict=True):
            converged += all(float(v[0]) > 0 for v in ans.values())
            why = _judge(model, ans, r, tol_mm)
            if why:
                key = why.split(" (")[0]  # the cause, without this request's figure
                failures[key] = failures.get(key, 0) + 1
            else:
                ok += 1
        out[kind] = {
            "median_us": float(np.median(ns)) / 1e3,
            "p99_us": float(np.percentile(ns, 99)) / 1e3,
            "success_rate": ok / len(reqs),
            "converged_rate": converged / len(reqs),
            "failures": failures,
        }
    out["settings"] = {
        "package": f"pytracik {getattr(tracik, '__version__', '')}".strip(),
        "timeout_s": timeout_s,
        "epsilon_m": epsilon,
        "seed": "zero",
        "success_tolerance_mm": tol_mm,
        "chains": {f: f"{base} -> {f} ({len(n)} joints)" for f, (base, n) in CHAINS.items()},
    }
    return out


def _judge(model: RobotModel, ans: dict[str, Any], req: PoseRequest, tol_mm: float) -> str:
    joints: dict[str, float] = {}
    for f, (_, names) in CHAINS.items():
        a = np.asarray(ans[f], dtype=float)
        if a[0] <= 0:
            return "TRAC-IK found no solution"
        for n, v in zip(names, a[1:], strict=True):
            joints.setdefault(n, float(v))  # one Joint_0: chain 1's; the FK check judges it
    return check_solution(model, joints, req, tol_mm)
