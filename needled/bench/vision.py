"""``needled bench vision``: the thesis's tracker comparison (ch. 7.2.1, tables 8.2-8.5)
reproduced against the simulator's ground truth.

Translation runs drive the top side joint (Joint_1_1) and the middle joint (Joint_3_1)
stepwise through their whole ranges at once, tracking the thesis's four markers (the two
joint markers and Ref_1, Ref_2); rotation runs drive Joint_0 (markers Joint_0, Ref_0,
Ref_1). Every run places the robot differently under the camera (a perturbed camera pose,
other joints at random fixed values) and draws new clutter and noise, with the default
``[sim.camera]`` error model. Frames are rendered once per run and every tracker runs on
the same frames in this process; the per-frame time covers tracking + measurement on the
full 1280 x 720 frame, on one core (``cv2.setNumThreads(1)``).

A run fails for a tracker (the thesis repeated such runs) when a driven joint's error
exceeds 5 mm / 2 deg or it has no valid value for more than 10 frames in a row; RMS and
repeatability are over the runs that did not fail.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from needled.sim.render import SimRenderer
from needled.sim.settings import SimCameraConfig
from needled.vision.detect import ColourBands, MarkerClass
from needled.vision.frame import Frame
from needled.vision.markers import MarkerModel
from needled.vision.measure import JointSolver, points_from_observations
from needled.vision.settings import VisionConfig
from needled.vision.trackers import make_tracker

TRACKERS = ("roi_kalman", "kcf", "csrt", "mosse", "medianflow")
SIDE, MIDDLE, ROT = "Joint_1_1", "Joint_3_1", "Joint_0"
TRANSLATION_MARKERS = ("Joint_1_1", "Joint_3_1", "Ref_1", "Ref_2")
ROTATION_MARKERS = ("Joint_0", "Ref_0", "Ref_1")
FAIL_MM, FAIL_DEG, FAIL_GAP = 5.0, 2.0, 10
# Thesis tables 8.2 (repeatability) and 8.3 (accuracy), mm: (middle motor, side motor).
THESIS = {
    "csrt": {"repeatability_mm": (2.011, 2.256), "accuracy_mm": (3.574, 3.772)},
    "kcf": {"repeatability_mm": (1.169, 1.964), "accuracy_mm": (3.181, 4.195)},
    "medianflow": {"repeatability_mm": (0.546, 1.868), "accuracy_mm": (2.754, 5.965)},
    "mosse": {"repeatability_mm": (0.742, 1.278), "accuracy_mm": (2.476, 4.093)},
}
THESIS_FAILED_RUNS = {"csrt": 0, "kcf": 0, "mosse": 2, "medianflow": 4}  # of 14


def stepper_profile(
    lo: float, hi: float, steps: int, duration_s: float, rise_s: float = 0.03
) -> Callable[[float], float]:
    """A pneumatic stepper driven from ``lo`` to ``hi`` in ``steps`` equal steps, each a
    smooth ``rise_s`` transition, evenly spread over ``duration_s``."""
    rate = steps / duration_s
    size = (hi - lo) / steps
    rise_s = min(rise_s, 0.8 / rate)  # each step ends before the next begins

    def q(t: float) -> float:
        k = max(t, 0.0) * rate
        i = math.floor(k)
        f = min(max((k - i) / (rate * rise_s), 0.0), 1.0)
        return min(lo + size * (i + f * f * (3 - 2 * f)), hi)

    return q


def _perturbed_camera(base: SimCameraConfig, rng: np.random.Generator) -> SimCameraConfig:
    x, y, z = base.position_mm
    return base.model_copy(
        update={
            "position_mm": (
                x + rng.uniform(-15, 15),
                y + rng.uniform(-15, 15),
                z + rng.uniform(-20, 20),
            ),
            "tilt_x_deg": base.tilt_x_deg + rng.uniform(-2, 2),
            "tilt_y_deg": base.tilt_y_deg + rng.uniform(-2, 2),
            "yaw_deg": base.yaw_deg + rng.uniform(-10, 10),
        }
    )


def _render_run(
    model: MarkerModel,
    cam: SimCameraConfig,
    joints_at: Callable[[float], dict[str, float]],
    n_frames: int,
    seed: int,
) -> list[Frame]:
    renderer = SimRenderer(cam, model, seed=seed)
    rng = np.random.default_rng(seed + 7)
    frames = []
    for k in range(n_frames):
        if k > 0 and rng.random() < cam.drop_probability:
            continue  # a dropped frame: the trackers see a double time step
        frames.append(renderer.render(k / cam.fps_hz, joints_at, k))
    return frames


def _track_run(
    kind: str,
    frames: Sequence[Frame],
    classes: list[MarkerClass],
    bands: ColourBands,
    vcfg: VisionConfig,
    solver: JointSolver,
    radius: dict[str, float],
    truth: Callable[[float], dict[str, float]],
    driven: Sequence[str],
) -> tuple[dict[str, list[float]], list[float], int]:
    """Errors per driven joint per frame (mm or deg, nan = no value), frame times (ms) and
    the tracker's own failure count."""
    tracker = make_tracker(kind, classes, bands, vcfg.detect, vcfg.measure, vcfg.track)
    solver.reset()  # every tracker learns the camera's scale from scratch
    errors: dict[str, list[float]] = {j: [] for j in driven}
    times = []
    for fr in frames:
        t0 = time.perf_counter()
        obs = tracker.update(fr)
        readings = solver.solve(points_from_observations(obs, fr.intrinsics, radius))
        times.append((time.perf_counter() - t0) * 1000.0)
        q_true = truth(fr.capture_s)
        for j in driven:
            r = readings[j]
            scale = 180.0 / math.pi if r.revolute else 1000.0
            errors[j].append((r.q - q_true[j]) * scale if r.valid else math.nan)
    return errors, times, tracker.failures


def _failed(err: list[float], limit: float) -> bool:
    gap = 0
    for e in err:
        if math.isnan(e):
            gap += 1
            if gap > FAIL_GAP:
                return True
            continue
        gap = 0
        if abs(e) > limit:
            return True
    return False


def _repeatability(per_run: list[tuple[list[float], list[int]]]) -> float:
    """Mean over joint positions (step levels) of the std across runs of the mean error."""
    levels: dict[int, list[float]] = {}
    for err, lvl in per_run:
        by: dict[int, list[float]] = {}
        for e, k in zip(err, lvl, strict=True):
            if not math.isnan(e):
                by.setdefault(k, []).append(e)
        for k, es in by.items():
            levels.setdefault(k, []).append(statistics.fmean(es))
    stds = [statistics.pstdev(v) for v in levels.values() if len(v) >= 2]
    return statistics.fmean(stds) if stds else math.nan


def _rms(values: list[float]) -> float:
    v = [x for x in values if not math.isnan(x)]
    return math.sqrt(statistics.fmean([x * x for x in v])) if v else math.nan


def run(args: argparse.Namespace) -> dict[str, object]:
    cv2.setNumThreads(1)
    model = MarkerModel.from_urdf(args.urdf)
    vcfg = VisionConfig()
    cam0 = SimCameraConfig()
    bands = ColourBands(vcfg.colours)
    all_classes = [
        MarkerClass(s.name, bands.classify_rgba(s.rgba), s.radius_m) for s in model.specs
    ]
    radius = {s.name: s.radius_m for s in model.specs}
    solver = JointSolver(model, vcfg.pairs, vcfg.measure)
    # Every joint steps at the rate the motors really hold loaded (8 steps/s: a side crosses
    # its range in 14 s, the rotation in 42 s); fewer frames cover part of it at that speed.
    steps = {SIDE: args.side_steps, MIDDLE: args.middle_steps, ROT: args.rotation_steps}
    duration = {j: steps[j] / args.step_rate_hz for j in steps}
    profiles = {j: stepper_profile(*model.joint_range(j), steps[j], duration[j]) for j in steps}
    trackers = [t for t in args.trackers.split(",") if t]
    res: dict[str, dict[str, list]] = {
        t: {"err": [], "times": [], "fails": [], "own": []} for t in trackers
    }
    all_marker_times: list[float] = []
    rng = np.random.default_rng(args.seed)
    t_start = time.perf_counter()
    for group, driven, names in (
        ("translation", (SIDE, MIDDLE), TRANSLATION_MARKERS),
        ("rotation", (ROT,), ROTATION_MARKERS),
    ):
        classes = [c for c in all_classes if c.name in names]
        for run_i in range(args.runs):
            cam = _perturbed_camera(cam0, rng)
            fixed = {
                j: float(rng.uniform(0.5 * lo, 0.5 * hi))
                for j in (SIDE, MIDDLE, ROT, "Joint_1_2")
                for lo, hi in [model.joint_range(j)]
                if j not in driven
            }

            def truth(
                t: float, fixed: dict[str, float] = fixed, driven: tuple[str, ...] = driven
            ) -> dict[str, float]:
                return {**fixed, **{j: profiles[j](t) for j in driven}}

            seed = int(rng.integers(1 << 30))
            frames = _render_run(model, cam, truth, args.frames, seed)
            levels = {
                j: [
                    round(
                        (profiles[j](f.capture_s) - model.joint_range(j)[0])
                        / ((model.joint_range(j)[1] - model.joint_range(j)[0]) / steps[j])
                    )
                    for f in frames
                ]
                for j in driven
            }
            for kind in trackers:
                errs, times, own = _track_run(
                    kind, frames, classes, bands, vcfg, solver, radius, truth, driven
                )
                failed = any(_failed(errs[j], FAIL_DEG if j == ROT else FAIL_MM) for j in driven)
                r = res[kind]
                r["times"] += times
                r["own"].append(own)
                r["fails"].append((group, run_i, failed))
                for j in driven:
                    r["err"].append((j, run_i, failed, errs[j], levels[j]))
            if group == "translation" and "roi_kalman" in trackers and run_i == 0:
                _, t_all, _ = _track_run(
                    "roi_kalman", frames, all_classes, bands, vcfg, solver, radius, truth, driven
                )
                all_marker_times += t_all
            del frames
    rows = []
    for kind in trackers:
        r = res[kind]
        ok = [e for e in r["err"] if not e[2]]
        per_joint: dict[str, dict[str, object]] = {}
        reps: dict[str, float] = {}
        rmss: dict[str, float] = {}
        for j in (SIDE, MIDDLE, ROT):
            runs_j = [(e[3], e[4]) for e in ok if e[0] == j]
            flat = [x for err, _ in runs_j for x in err]
            rmss[j], reps[j] = _rms(flat), _repeatability(runs_j)
            per_joint[j] = {
                "rms": rmss[j],
                "repeatability": reps[j],
                "runs_ok": len(runs_j),
                "unit": "deg" if j == ROT else "mm",
            }
        trans = [x for e in ok if e[0] in (SIDE, MIDDLE) for x in e[3]]
        rep = [reps[j] for j in (SIDE, MIDDLE)]
        times = sorted(r["times"])
        rows.append(
            {
                "tracker": kind,
                "rms_mm": _rms(trans),
                "rotation_rms_deg": rmss[ROT],
                "repeatability_mm": statistics.fmean([x for x in rep if not math.isnan(x)])
                if any(not math.isnan(x) for x in rep)
                else math.nan,
                "failures": sum(1 for f in r["fails"] if f[2]),
                "median_frame_ms": statistics.median(times),
                "p99_frame_ms": float(np.percentile(times, 99)),
                "runs": len(r["fails"]),
                "tracker_reported_failures": int(sum(r["own"])),
                "per_joint": per_joint,
            }
        )
    by = {row["tracker"]: row for row in rows}
    out: dict[str, object] = {
        "trackers": rows,
        "thesis": {
            "tables_8_2_8_3_mm_middle_side": THESIS,
            "failed_runs_of_14": THESIS_FAILED_RUNS,
        },
        "setup": {
            "runs_per_group": args.runs,
            "frames_per_run": args.frames,
            "frame_px": [cam0.width_px, cam0.height_px],
            "fps_hz": cam0.fps_hz,
            "step_rate_hz": {j: steps[j] / duration[j] for j in steps},
            "markers_tracked": {
                "translation": list(TRANSLATION_MARKERS),
                "rotation": list(ROTATION_MARKERS),
            },
            "threads": 1,
            "seed": args.seed,
            "bench_wall_s": time.perf_counter() - t_start,
        },
    }
    if "roi_kalman" in by and "kcf" in by:
        out["speedup_vs_kcf"] = by["kcf"]["median_frame_ms"] / by["roi_kalman"]["median_frame_ms"]
    if all_marker_times:
        out["roi_kalman_all_7_markers_median_frame_ms"] = statistics.median(all_marker_times)
    return out


def _clean(x: object) -> object:
    """NaN (no value) -> null, so the output is strict JSON."""
    if isinstance(x, float):
        return None if math.isnan(x) or math.isinf(x) else x
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    return x


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="needled bench vision", description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--runs", type=int, default=7, help="runs per group (thesis: 7)")
    ap.add_argument("--frames", type=int, default=120, help="frames per run (30 fps)")
    ap.add_argument(
        "--step-rate-hz",
        type=float,
        default=8.0,
        help="steps per second of every joint (the T-26 holds full force to ~8 Hz)",
    )
    ap.add_argument("--trackers", default=",".join(TRACKERS))
    ap.add_argument(
        "--urdf", default=str(Path(__file__).resolve().parents[2] / "urdf" / "needle_robot.urdf")
    )
    ap.add_argument("--seed", type=int, default=1)
    # Steps over each joint's range: T-26 side 0.625 mm (112 over 70 mm), middle ~100,
    # rotation 340 (SPEC section 1).
    ap.add_argument("--side-steps", type=int, default=112)
    ap.add_argument("--middle-steps", type=int, default=100)
    ap.add_argument("--rotation-steps", type=int, default=340)
    args = ap.parse_args(argv)
    if args.runs < 1 or args.frames < 10:
        ap.error("need --runs >= 1 and --frames >= 10")
    unknown = set(args.trackers.split(",")) - set(TRACKERS)
    if unknown:
        ap.error(f"unknown trackers {sorted(unknown)}")
    out = _clean(run(args))
    if args.json:
        print(json.dumps(out, allow_nan=False))
    else:
        assert isinstance(out, dict)
        for row in out["trackers"]:
            print(
                f"{row['tracker']:>10}: rms {row['rms_mm']} mm, rot {row['rotation_rms_deg']} "
                f"deg, rep {row['repeatability_mm']} mm, failures {row['failures']}/"
                f"{row['runs']}, median {row['median_frame_ms']:.2f} ms, "
                f"p99 {row['p99_frame_ms']:.2f} ms"
            )
        if "speedup_vs_kcf" in out:
            print(f"roi_kalman is {out['speedup_vs_kcf']:.1f}x faster than KCF")
    return 0


if __name__ == "__main__":
    sys.exit(main())
