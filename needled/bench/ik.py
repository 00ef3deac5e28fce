"""``needled bench ik``: closed-form needle-line IK vs the numerical solver, same process.

- ``requests`` seeded random *reachable* requests: random actuated joints inside their
  limits, random insertion depth inside the depth and needle-length limits, entry = the
  line's skin crossing, target = the tip (built by Pinocchio FK, not by our IK). Poses whose
  needle hits the frame are redrawn (they are not reachable requests).
- Ours and the numerical solver (Levenberg–Marquardt on the Pinocchio model with random
  restarts, TRAC-IK style) solve the same requests; per-request ``perf_counter_ns``,
  warm-up excluded. Both include FK verification and the collision check.
- ``trac_ik``: TRAC-IK itself (``pytracik``, Speed and Distance) on the first
  ``--trac-ik-requests``, one pose and two end effectors as the thesis used it, beside ours
  timed again on the same requests; both judged by one FK check (see
  :mod:`needled.bench.tracik`). ``speedup_vs_trac_ik`` is TRAC-IK Speed over ours, median and
  p99. TRAC-IK checks no collisions; ours does, and its time without is given beside.
- ``cross_check``: random (entry, target) pairs in a box larger than the workspace (target
  ±70 mm in x/y, 0…80 mm deep; entry within ±15 mm of it at the skin). Every "reachable"
  answer of ours is re-checked by an independent FK + limit check; every refusal is given
  to the numerical solver, which must not find a valid solution.
- ``step_aware``: target-only whole-step plans vs naive per-joint rounding, on the first
  ``--step-requests`` targets.

Prints one JSON object with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from needled.bench import tracik
from needled.kinematics.ik import ClosedFormIK
from needled.kinematics.model import RobotModel
from needled.kinematics.numik import NumericalIK
from needled.kinematics.settings import KinematicsConfig
from needled.kinematics.stepplan import StepPlanner
from needled.kinematics.steps import StepModel
from needled.kinematics.targetonly import TargetOnlyPlanner

_ACT = ("Joint_0", "Joint_1_1", "Joint_1_2", "Joint_3_1")


def reachable_requests(ik: ClosedFormIK, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` (entry_mm, target_mm) pairs built by FK from in-limit joints."""
    return [(e, t) for e, t, _ in drawn_requests(ik, n, seed)]


def drawn_requests(
    ik: ClosedFormIK, n: int, seed: int
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``n`` (entry_mm, target_mm, q) triples: the line and the Pinocchio ``q`` it came from."""
    g, lo, hi = ik.geo, ik.geo.lower, ik.geo.upper
    rng = np.random.default_rng(seed)
    model = ik.model
    data, gdata = model.new_data(), ik.collision.new_data()
    out: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    while len(out) < n:
        j = {k: float(rng.uniform(lo[k], hi[k])) for k in _ACT}
        v = g.top_v0_m + g.s_y_top * j["Joint_3_1"]  # bottom slider follows the needle
        q = model.q_from_joints({**j, "Joint_3_2": g.s_y_bot * (v - g.bot_v0_m)})
        p = model.needle_points_m(q, data)
        a, b = p["top_guide"], p["bottom_guide"]
        d = (b - a) / np.linalg.norm(b - a)
        skin = a + d * (a[2] / -d[2])
        room = min(
            ik.cfg.max_insertion_mm * 1e-3, g.needle_length_m - float(np.linalg.norm(skin - a))
        )
        target = skin + d * rng.uniform(0.0, max(0.0, room))
        # Collision of this exact pose (passive tilt set from the guides), independent of IK.
        tilt = float(np.arctan2(-((b - a) @ _u_axis(ik, j["Joint_0"])), a[2] - b[2]))
        q[model.joints["Joint_2_1"].index_q] = g.s_tilt_top * tilt
        q[model.joints["Joint_2_2"].index_q] = g.s_tilt_bot * tilt
        ins1 = float(np.linalg.norm(target - a)) - g.tip_dist_top_m
        ins2 = float(np.linalg.norm(target - b)) - g.tip_dist_bot_m
        q[model.joints["Joint_4_1"].index_q] = g.s_ins_top * ins1
        q[model.joints["Joint_4_2"].index_q] = g.s_ins_bot * ins2
        if ik.cfg.collision_check and ik.collision.check_q(q, data, gdata) is not None:
            continue
        out.append((skin * 1e3, target * 1e3, q))
    return out


def _u_axis(ik: ClosedFormIK, phi: float) -> np.ndarray:
    gam = ik.geo.u_angle0_rad + ik.geo.s_rot * phi
    return np.array([np.cos(gam), np.sin(gam), 0.0])


def _independent_ok(ik: ClosedFormIK, joints: dict[str, float], t: np.ndarray) -> bool:
    """Limits from the URDF and Pinocchio FK of both chains, without the solver's code."""
    for name, info in ik.model.joints.items():
        if not info.lower - 1e-9 <= joints[name] <= info.upper + 1e-9:
            return False
    p = ik.model.needle_points_m(ik.model.q_from_joints(joints))
    return bool(
        np.linalg.norm(p["needle_tip_1"] * 1e3 - t) <= 1e-6
        and np.linalg.norm(p["needle_tip_2"] * 1e3 - t) <= 1e-6
    )


def _trac_ik(
    ik: ClosedFormIK, drawn: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
) -> dict[str, object]:
    """TRAC-IK rows on these requests beside ours timed again on the same ones, both judged
    by one FK check (:func:`needled.bench.tracik.check_solution`)."""
    reqs = tracik.pose_requests(ik.model, [q for *_, q in drawn], [(e, t) for e, t, _ in drawn])
    rows = tracik.trac_ik_rows(ik.model, reqs)
    if "missing" in rows:
        return {"trac_ik": rows, "speedup_vs_trac_ik": None}
    tol_mm = rows["settings"]["success_tolerance_mm"]
    ns, answers = [], []
    for e, t, _ in drawn:
        t0 = time.perf_counter_ns()
        answers.append(ik.solve_line(t, e))
        ns.append(time.perf_counter_ns() - t0)
    ok = sum(
        res.reachable and not tracik.check_solution(ik.model, res.joints, r, tol_mm)
        for res, r in zip(answers, reqs, strict=True)
    )
    no_coll = []  # TRAC-IK checks no collisions: ours without that check, for comparison
    for e, t, _ in drawn:
        t0 = time.perf_counter_ns()
        ik.solve_line(t, e, check_collision=False)
        no_coll.append(time.perf_counter_ns() - t0)
    om, o99 = float(np.median(ns)) / 1e3, float(np.percentile(ns, 99)) / 1e3
    sp = rows["speed"]
    return {
        "trac_ik": {
            **rows,
            "ours_same_requests": {
                "requests": len(reqs),
                "median_us": om,
                "p99_us": o99,
                "success_rate": ok / len(reqs),
                "median_us_without_collision_check": float(np.median(no_coll)) / 1e3,
            },
        },
        "speedup_vs_trac_ik": {"median": sp["median_us"] / om, "p99": sp["p99_us"] / o99},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="needled bench ik", description=__doc__.split("\n")[0])
    ap.add_argument("--requests", type=int, default=10_000)
    ap.add_argument(
        "--baseline-requests",
        type=int,
        default=None,
        help="numerical solver on the first N requests only (default: all)",
    )
    ap.add_argument(
        "--trac-ik-requests",
        type=int,
        default=2000,
        help="TRAC-IK (pytracik) Speed and Distance on the first N requests (0: skip)",
    )
    ap.add_argument("--cross-check", type=int, default=100, help="random box requests")
    ap.add_argument("--step-requests", type=int, default=500)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    cfg = KinematicsConfig()
    model = RobotModel.load()
    ik = ClosedFormIK(model, cfg)
    num = NumericalIK(ik.model, ik.cfg, seed=a.seed)
    drawn = drawn_requests(ik, a.requests, a.seed)
    reqs = [(e, t) for e, t, _ in drawn]
    for e, t in reqs[:200]:  # warm-up
        ik.solve_line(t, e)
    ours_ns, ok, worst = [], 0, 0.0
    for e, t in reqs:
        t0 = time.perf_counter_ns()
        r = ik.solve_line(t, e)
        ours_ns.append(time.perf_counter_ns() - t0)
        if r.reachable:
            ok += 1
            worst = max(worst, r.line_error_mm)
    nb = len(reqs) if a.baseline_requests is None else min(a.baseline_requests, len(reqs))
    base_ns, base_ok = [], 0
    for e, t in reqs[:nb]:
        t0 = time.perf_counter_ns()
        r = num.solve_line(t, e)
        base_ns.append(time.perf_counter_ns() - t0)
        base_ok += r.reachable
    trac = _trac_ik(ik, drawn[: a.trac_ik_requests]) if a.trac_ik_requests > 0 else None
    # Cross-check on a box much larger than the workspace.
    rng = np.random.default_rng(a.seed + 1)
    n_reach = bad_reach = refused = numeric_found = 0
    for _ in range(a.cross_check):
        t = np.array([rng.uniform(-70, 70), rng.uniform(-70, 70), rng.uniform(-80, 0)])
        e = np.array([t[0] + rng.uniform(-15, 15), t[1] + rng.uniform(-15, 15), 0.0])
        r = ik.solve_line(t, e)
        if r.reachable:
            n_reach += 1
            bad_reach += not _independent_ok(ik, r.joints, t)
        else:
            refused += 1
            numeric_found += num.solve_line(t, e).reachable
    sp = StepPlanner(ik, StepModel.from_config(cfg, model), TargetOnlyPlanner(ik))
    tip, naive, to_fail = [], [], 0
    for _, t in reqs[: a.step_requests]:
        p = sp.plan_target(t)
        if p.reachable:
            tip.append(p.tip_error_mm)
            naive.append(p.naive_tip_error_mm)
        else:
            to_fail += 1
    om, bm = float(np.median(ours_ns)) / 1e3, float(np.median(base_ns)) / 1e3
    out = {
        "requests": len(reqs),
        "ours": {
            "median_us": om,
            "p99_us": float(np.percentile(ours_ns, 99)) / 1e3,
            "success_rate": ok / len(reqs),
            "max_line_error_mm": worst,
        },
        "baseline": {
            "name": "Levenberg-Marquardt on the Pinocchio model, random restarts (TRAC-IK-like)",
            "requests": nb,
            "median_us": bm,
            "success_rate": base_ok / nb if nb else float("nan"),
        },
        "speedup_median": bm / om,
        **(trac or {}),
        "cross_check": {
            "requests": a.cross_check,
            "ours_reachable": n_reach,
            "ours_reachable_failing_independent_fk": bad_reach,
            "ours_refused": refused,
            "numeric_solved_where_ours_refused": numeric_found,
        },
        "step_aware": {
            "requests": len(tip) + to_fail,
            "target_only_failures": to_fail,
            "target_only_p95_tip_error_mm": float(np.percentile(tip, 95)) if tip else None,
            "naive_rounding_p95_tip_error_mm": float(np.percentile(naive, 95)) if naive else None,
        },
    }
    print(json.dumps(out) if a.json else json.dumps(out, indent=2))
    return 0
