"""``needled bench identify --json --robots 10``: identification against simulator truth.

Each robot is a fresh as-built simulated robot. It is learned as a user would (camera
calibration with the simulator's hand, calibration, identification through the daemon),
then the identification is scored against the simulator's truth:

- ``marker_error_mm``: where the identified model (its marker offsets, pitch, zeros, joint
  origin rotations) puts each marker at every stop of the sweep, against where the simulator
  truly had it, over all markers and stops, in the robot's frame: the two point sets are
  first brought together by the one rigid motion that fits them best (per robot). That
  motion is the fitted camera pose's error, a gauge of the fit, not of the robot: the
  camera calibration's principal-point error shifts every measured point alike (0.4 px is
  0.18 mm at 450 mm). Beside it the nominal model (markers, pitch and origins as the URDF
  and config give them) at the same zeros, aligned the same way;
- ``marker_error_camera_frame_mm``: the same without the alignment (the fitted camera
  pose as it is), which carries that shift;
- ``pitch_error_pct``: identified pitch scale against the true one (a coupled pair's mean);
- ``base_tilt_error_mrad``: how far the fitted camera pose tilts the base's up from the
  truth: the part of that pose every target, given in the base's frame, depends on, which
  the base's one marker leaves to its placement prior and the base plate's plane measures
  (each robot's ``base_plate`` says what the plate gave);
- ``base_yaw_error_mrad``, ``base_shift_error_mm``: the rest of that pose's error as the
  base frame's: its turn about the base's up, and where the target grid's centre
  (40 mm below its origin) lands (x, y, z), which Ref_0 alone measures.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from needled.bench import asbuilt, simrun
from needled.kinematics.identify_fit import IdentificationFit, Stop
from needled.kinematics.model import RobotModel
from needled.kinematics.steps import StepModel
from needled.sim.optics import camera_pose


def _score(cfg: Any, learned: asbuilt.LearnedRobot) -> dict[str, list[float]]:
    build, truth = learned.build, learned.markers_at_stops
    fit_info = learned.identification["fit"]
    robot = RobotModel.load(simrun.REPO / cfg.kinematics.urdf_path)
    steps = StepModel.from_config(cfg.kinematics, robot)
    fit = IdentificationFit(robot, steps, 0.4, free_scale=False)
    x = np.array(fit_info["parameters"])
    stops = [
        Stop(
            {int(c): int(n) for c, n in counts.items()},
            {n: np.zeros(3) for n in true},
            {int(c): int(g) for c, g in seg.items()},
        )
        for counts, seg, true in zip(
            fit_info["stop_counts"], fit_info["stop_segments"], truth, strict=True
        )
    ]
    fit.use_segments(stops)
    if len(x) != fit.layout.n:  # fitted with a free camera scale: that layout instead
        fit = IdentificationFit(robot, steps, 0.4, free_scale=True)
        fit.use_segments(stops)
    lay = fit.layout
    x_nominal = x.copy()
    x_nominal[: 3 * len(lay.markers)] = 0.0
    x_nominal[lay.i_pitch : lay.i_zero] = 1.0
    x_nominal[lay.i_tilt : lay.i_shift + 3 * len(lay.shifted)] = 0.0
    pred: dict[str, list[np.ndarray]] = {"ours": [], "nominal": []}
    true_mm: list[np.ndarray] = []
    for stop, true in zip(stops, truth, strict=True):
        for vec, key in ((x, "ours"), (x_nominal, "nominal")):
            at = fit.predict_mm(vec, stop)
            pred[key] += [np.asarray(at[n], dtype=np.float64) for n in at]
        true_mm += [np.asarray(true[n], dtype=np.float64) for n in fit.predict_mm(x, stop)]
    t = np.array(true_mm)
    camera_frame = np.linalg.norm(np.array(pred["ours"]) - t, axis=1)
    pitch = []
    joint_channel = {s.joint: c for c, s in steps.channels.items()}
    for j, p in learned.identification["pitch_scale"].items():
        true_scale = float(np.mean(build["pitch_scale"][joint_channel[j]]))
        pitch.append((p["scale"] / true_scale - 1.0) * 100.0)
    return {
        "base_tilt_error_mrad": [_base_tilt_error_mrad(cfg, fit, x)],
        **_base_place_error(cfg, fit, x),
        "marker_errors_mm": _aligned_errors(np.array(pred["ours"]), t).tolist(),
        "marker_errors_camera_frame_mm": camera_frame.tolist(),
        "nominal_marker_errors_mm": _aligned_errors(np.array(pred["nominal"]), t).tolist(),
        "pitch_errors_pct": pitch,
    }


def _base_tilt_error_mrad(cfg: Any, fit: IdentificationFit, x: np.ndarray) -> float:
    """How far the fitted camera pose tilts the base's up from where it truly is (mrad):
    what no marker but Ref_0 measures, and the base plate's plane does."""
    i = fit.layout.i_pose
    fitted = pin.exp3(x[i : i + 3]) @ np.array([0.0, 0.0, 1.0])
    r_rc, _t = camera_pose(cfg.sim.camera)  # robot -> camera is r_rc^T
    true = r_rc.T @ np.array([0.0, 0.0, 1.0])
    return math.acos(min(1.0, float(fitted @ true))) * 1000.0


def _base_place_error(cfg: Any, fit: IdentificationFit, x: np.ndarray) -> dict[str, list[float]]:
    """The fitted camera pose's error as the base frame's: the turn about the base's up
    (mrad) and where the target grid's centre (40 mm below the base's origin) lands, in
    the base's x, y, z (mm). What Ref_0 alone measures of the base."""
    i = fit.layout.i_pose
    r_fit, t_fit_mm = pin.exp3(x[i : i + 3]), x[i + 3 : i + 6]
    r_rc, t_rc = camera_pose(cfg.sim.camera)
    turn = r_rc @ r_fit  # identity where the fitted pose is the true one
    point_mm = np.array([0.0, 0.0, -40.0])  # bench targets' default grid
    landed_mm = r_rc @ (r_fit @ point_mm + t_fit_mm) + t_rc * 1000.0
    return {
        "base_yaw_error_mrad": [float(pin.log3(turn)[2]) * 1000.0],
        "base_shift_error_mm": [float(v) for v in landed_mm - point_mm],
    }


def _aligned_errors(pred_mm: np.ndarray, true_mm: np.ndarray) -> np.ndarray:
    """Distances (mm) between matched points (N x 3) after the least-squares rigid motion
    of ``pred_mm`` onto ``true_mm`` (Kabsch: rotation from the SVD of the covariance, a
    reflection ruled out)."""
    pc, tc = pred_mm.mean(axis=0), true_mm.mean(axis=0)
    u, _s, vt = np.linalg.svd((pred_mm - pc).T @ (true_mm - tc))
    d = float(np.sign(np.linalg.det(vt.T @ u.T)))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return np.asarray(np.linalg.norm((pred_mm - pc) @ r.T + tc - true_mm, axis=1))


def _lost_score(found: list[dict[str, Any]], true_at: list[int]) -> dict[str, Any]:
    """Lost steps found against the truth: at the stop, or the one after (a step lost
    arriving at a stop the joint did not move to shows where it next moves)."""
    found_at = sorted({int(f["at_stop"]) for f in found})
    hits = [k for k in true_at if k in found_at or k + 1 in found_at]
    false = [k for k in found_at if k not in true_at and k - 1 not in true_at]
    return {
        "lost_true_at_stops": true_at,
        "lost_found_at_stops": found_at,
        "lost_missed": len(true_at) - len(hits),
        "lost_false": len(false),
    }


def _rms_max(values: list[float]) -> dict[str, float]:
    arr = np.abs(np.asarray(values))
    return {"rms": round(float(np.sqrt(np.mean(arr**2))), 4), "max": round(float(arr.max()), 4)}


async def _main(args: argparse.Namespace) -> dict[str, Any]:
    simrun.quiet()
    scores, failures, robots = [], [], []
    learned_all: list[asbuilt.LearnedRobot] = []
    t_start = time.monotonic()
    with simrun.temp_dir() as tmp:
        for i in range(args.robots):
            seed = args.seed + i
            try:
                learned = await asbuilt.learn(seed, Path(tmp))
                _nominal, ours = asbuilt.configs(seed, Path(tmp))
                score = _score(ours, learned)
                fit = learned.identification["fit"]
                cam, true_cam = learned.camera["intrinsics"], learned.build["camera_true"]
                row = {
                    "seed": seed,
                    "marker_error_rms_mm": _rms_max(score["marker_errors_mm"])["rms"],
                    "marker_error_camera_frame_rms_mm": _rms_max(
                        score["marker_errors_camera_frame_mm"]
                    )["rms"],
                    "residual_rms_mm": fit["residual_rms_mm"],
                    "base_tilt_error_mrad": round(score["base_tilt_error_mrad"][0], 3),
                    "base_yaw_error_mrad": round(score["base_yaw_error_mrad"][0], 3),
                    "base_shift_error_mm": [round(v, 3) for v in score["base_shift_error_mm"]],
                    "base_plate": fit.get("base_plate"),
                    "stops": fit["stops"],
                    "unobservable": len(fit["unobservable"]),
                    "camera_rms_px": round(learned.camera["reprojection_rms_px"], 3),
                    "camera_focal_error_pct": round(
                        max(abs(cam[k] / true_cam[k] - 1.0) for k in ("fx_px", "fy_px")) * 100,
                        4,
                    ),
                    "camera_principal_point_error_px": round(
                        max(abs(cam[k] - true_cam[k]) for k in ("cx_px", "cy_px")), 3
                    ),
                    "lost_steps_found": len(fit.get("lost_steps_found", [])),
                    **_lost_score(fit.get("lost_steps_found", []), learned.lost_at_stops),
                    **{k: round(v, 1) for k, v in learned.timings_s.items()},
                }
                # Only a robot scored whole counts: a failure part-way leaves no half row.
                scores.append(score)
                learned_all.append(learned)
                robots.append(row)
            except Exception as exc:  # a failed robot is a result, not a crash
                failures.append(f"seed {seed}: {exc!r}")
            if not args.json:
                print(f"robot {i + 1}/{args.robots} done", file=sys.stderr)
    cfg = simrun.bench_config(args.seed, Path("/tmp"))
    out: dict[str, Any] = {
        "robots": len(scores),
        "failures": failures,
        "duration_s": round(time.monotonic() - t_start, 1),
        "error_model": asbuilt.error_model(cfg),
        "length_reference": (
            "camera calibration: the ChArUco board (print scale drawn), its width measured"
            f" by caliper (sigma {asbuilt.CALIPER_MM} mm over 270 mm)"
        ),
        "per_robot": robots,
    }
    if robots:
        out["marker_error_mm"] = _rms_max([e for s in scores for e in s["marker_errors_mm"]])
        out["marker_error_camera_frame_mm"] = _rms_max(
            [e for s in scores for e in s["marker_errors_camera_frame_mm"]]
        )
        out["pitch_error_pct"] = _rms_max([e for s in scores for e in s["pitch_errors_pct"]])
        out["base_tilt_error_mrad"] = _rms_max(
            [e for s in scores for e in s["base_tilt_error_mrad"]]
        )
        out["base_yaw_error_mrad"] = _rms_max([e for s in scores for e in s["base_yaw_error_mrad"]])
        out["base_shift_error_mm"] = _rms_max([e for s in scores for e in s["base_shift_error_mm"]])
        out["nominal"] = {
            "marker_error_mm": _rms_max([e for s in scores for e in s["nominal_marker_errors_mm"]]),
            "pitch_error_pct": _rms_max(
                [
                    (1.0 / float(np.mean(p)) - 1.0) * 100.0
                    for lr in learned_all
                    for p in lr.build["pitch_scale"]
                ]
            ),
        }
        out["camera_calibration"] = {
            "reprojection_rms_px_max": max(r["camera_rms_px"] for r in robots),
            "focal_error_pct_max": max(r["camera_focal_error_pct"] for r in robots),
            "principal_point_error_px_max": max(
                r["camera_principal_point_error_px"] for r in robots
            ),
        }
        out["identification_s_mean"] = round(
            sum(r["identification_s"] for r in robots) / len(robots), 1
        )
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="needled bench identify", description=__doc__)
    ap.add_argument("--robots", type=int, default=10)
    ap.add_argument("--seed", type=int, default=3000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out = asyncio.run(_main(args))
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))
    return 0 if out.get("robots") and not math.isnan(out.get("duration_s", 0.0)) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
