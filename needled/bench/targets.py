"""``needled bench targets --json``: the thesis's target test, against simulator truth.

14 targets on a plane at a known depth; 10 repetitions, each on a fresh simulated robot (new
power-up positions, coupled mismatch and tooth offsets) calibrated through the daemon; each
target planned (target-only), approved, positioned under camera supervision and "inserted"
by the simulated hand (needle play in both guides, depth error), which pushes at
``--hand-speed-mm-s`` while the camera measures the depth from the needle-hub marker; the
clinician confirms once the measured depth has settled. Error = true needle tip (simulator
truth) to target; depth error = the depth the camera measured at that confirmation to the
true depth below the skin along the real needle. The camera runs at 30 fps throughout and
the event-loop lag is recorded for the whole run. Beside it, from the same plans: the tip
error the plan would have with every joint rounded to its nearest step (no step-aware
search), as the baseline; and the model's share of the error: the tip a needle without play,
pushed the plan's push, would reach on the line the robot truly holds (the guide holes
where the simulator has them against where the planning model puts them).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from needled.bench import asbuilt, simrun
from needled.daemon import Daemon
from needled.kinematics.model import BOTTOM_GUIDE, TOP_GUIDE
from needled.motion.controller import MotionError
from needled.procedure.errors import RequestError
from needled.procedure.machine import State, WrongState
from needled.sim.control import SimError


def target_grid(depth_mm: float) -> list[tuple[float, float, float]]:
    """14 targets, 7 x 2, 10 mm apart, on the plane ``z = -depth_mm`` (robot frame, mm)."""
    return [(x, y, -depth_mm) for y in (-10.0, 10.0) for x in np.arange(-30.0, 31.0, 10.0)]


async def _calibrate(d: Daemon, seed: int, failures: list[str]) -> bool:
    """Calibrate as the clinician would: a failed calibration is reported and tried again
    once. False after a second failure: the repetition's remaining targets are not tried."""
    for _ in range(2):
        try:
            await simrun.calibrate(d)
            return True
        except (RuntimeError, TimeoutError) as exc:
            print(f"seed {seed}: calibration failed: {exc}", file=sys.stderr, flush=True)
            failures.append(f"seed {seed}: {exc}")
    return False


def _bound_s(d: Daemon, steps: dict[int, int]) -> float:
    """The least time the move can take: its longest channel's travel at the motors' safe
    rate, every channel moving at once."""
    now = d.service.controller.reported_steps or {}
    rate = d.cfg.motion.max_step_rate_hz
    return max((abs(s - now.get(c, s)) for c, s in steps.items()), default=0) / rate


async def _one_target(d: Daemon, target: tuple[float, float, float]) -> dict[str, Any]:
    """Plan, approve, position, insert (simulated hand) and retract one target."""
    svc = d.service
    plan = await svc.submit_target("robot", target, None, None, "bench")
    if not plan.reachable:
        return {"target_mm": target, "reachable": False, "reason": plan.step_plan.reason}
    bound_s = _bound_s(d, plan.step_plan.steps)
    t0 = asyncio.get_running_loop().time()
    await svc.approve(plan.plan_id, "bench")
    state = await simrun.wait_state(d, State.POSITIONING, 120.0)
    positioning_s = asyncio.get_running_loop().time() - t0
    if state != State.POSITIONED:
        reason = f"{state.value}: {d.service.machine.latched_reason or 'no latched cause'}"
        return {"target_mm": target, "reachable": True, "failed": True, "reason": reason}
    bound_mm = svc.guidance()["tip_error_bound_95_mm"]  # as the clinician is shown it
    line = await _model_line(d, plan.step_plan.joints, target)
    await svc.insertion("start", "bench")
    await _until_depth_settles(d)
    await svc.insertion("complete", "bench")
    final = svc.insert.final
    if svc.insert.true_tip_mm is None or svc.last_position is None or final is None:
        raise RuntimeError("inserted without a true tip or a positioning result")
    err = float(np.linalg.norm(np.subtract(svc.insert.true_tip_mm, target)))
    measured = final.get("measured_depth_mm")
    result = {
        "measured_depth_mm": measured,
        "depth_measure": final.get("depth_measure"),
        "true_depth_mm": final.get("sim_true_depth_mm"),
        "depth_error_mm": None
        if measured is None or final.get("sim_true_depth_mm") is None
        else float(measured - final["sim_true_depth_mm"]),
        "target_mm": target,
        "reachable": True,
        "error_mm": err,
        "tip_error_bound_95_mm": bound_mm,
        "naive_rounding_tip_error_mm": plan.step_plan.naive_tip_error_mm,
        "planned_tip_error_mm": plan.step_plan.tip_error_mm,
        "corrected_steps": svc.last_position.corrections,
        "check_frames": list(svc.last_position.check_frames),
        "positioning_s": positioning_s,
        "positioning_bound_s": bound_s,
        **line,
    }
    await svc.insertion("retract", "bench")
    await svc.insertion("retracted", "bench")
    return result


async def _model_line(
    d: Daemon, joints: dict[str, float], target: tuple[float, float, float]
) -> dict[str, Any]:
    """The model's share of the tip error: the guide holes where the planning model puts
    them against where the simulator truly has them (both robot frame, mm), and the tip a
    needle with no play in either hole, pushed the plan's push, would reach. What is left of
    the tip error is the needle's play and the hand's."""
    if d.sim is None or d.sim.client is None:
        return {}
    model = d.kinematics.model
    assert model is not None  # a plan was made
    pts = model.needle_points_m(model.q_from_joints(joints))
    top, bottom = (np.asarray(pts[f]) * 1e3 for f in (TOP_GUIDE, BOTTOM_GUIDE))
    try:
        truth = await d.sim.client.request("guides", planned_joints=joints)
    except SimError as exc:
        return {"model_line": f"simulator truth unreadable: {exc}"}
    true_top, true_bottom = (np.asarray(truth[k]) for k in ("top_mm", "bottom_mm"))
    axis = (bottom - top) / np.linalg.norm(bottom - top)
    push_mm = float((np.asarray(target) - top) @ axis)
    true_axis = (true_bottom - true_top) / np.linalg.norm(true_bottom - true_top)
    tip = true_top + push_mm * true_axis
    return {
        "model_tip_error_mm": float(np.linalg.norm(tip - np.asarray(target))),
        "top_guide_error_mm": [float(v) for v in true_top - top],
        "bottom_guide_error_mm": [float(v) for v in true_bottom - bottom],
        # Where each joint truly is against the plan's value (mm or mrad): the zero's and the
        # pitch's part of the guides' error; and each coupled carriage's skew (mrad).
        "joint_error": {
            j: round(1e3 * (float(v) - joints.get(j, 0.0)), 4)
            for j, v in truth.get("joints_si", {}).items()
        },
    }


async def _until_depth_settles(d: Daemon) -> None:
    """Watch the measured depth as the clinician does: until it has not moved 0.2 mm in
    half a second, or the hand should long have arrived. A robot without a needle-hub
    marker waits only the hand's time."""
    loop = asyncio.get_running_loop()
    g = d.service.guidance()
    speed_mm_s = d.cfg.sim.needle.hand_speed_mm_s
    give_up_s = loop.time() + 2.0 * g["insertion_depth_mm"] / speed_mm_s + 3.0
    history: list[tuple[float, float]] = []
    while loop.time() < give_up_s:
        await asyncio.sleep(0.05)
        depth = d.service.guidance().get("measured_depth_mm")
        if depth is None:
            continue
        now = loop.time()
        history = [(t, v) for t, v in history if now - t <= 0.5] + [(now, depth)]
        span_s = now - history[0][0]
        moved = max(v for _, v in history) - min(v for _, v in history)
        if span_s >= 0.45 and moved < 0.2:
            return


async def _recover(d: Daemon, seed: int, failures: list[str]) -> bool:
    """After a failed target, as a clinician would: reset, take the needle out, drop the
    plan, recalibrate if the zero is gone. Whether the robot is calibrated again."""
    try:
        await simrun.clear_procedure(d)
    except (WrongState, RequestError, MotionError) as exc:
        failures.append(f"seed {seed}: recovery failed in {d.state.value}: {exc}")
        return False
    if d.state == State.UNCALIBRATED:
        return await _calibrate(d, seed, failures)
    return d.state in (State.READY, State.POSITIONED)


async def _repetition(
    cfg: Any,
    seed: int,
    targets: list[tuple[float, float, float]],
    lag: simrun.LagRecorder,
    calibration_failures: list[str],
    cpu: simrun.CpuMeter,
    faults: list[str],
    clock_gaps_ms: list[float],
) -> list[dict[str, Any]]:
    d = Daemon(cfg)
    await d.start()
    lag_task = asyncio.get_running_loop().create_task(lag.run())
    cpu.begin(d)
    out: list[dict[str, Any]] = []
    try:
        calibrated = await _calibrate(d, seed, calibration_failures)
        for target in targets:
            if not calibrated:
                out.append(
                    {
                        "target_mm": target,
                        "reachable": True,
                        "failed": True,
                        "reason": "not calibrated",
                    }
                )
                continue
            try:
                result = await _one_target(d, target)
            except (WrongState, RequestError, MotionError, RuntimeError, TimeoutError) as exc:
                # Whatever the daemon refused or latched meanwhile: a result with its cause.
                cause = d.service.machine.latched_reason or "no latched cause"
                result = {
                    "target_mm": target,
                    "reachable": True,
                    "failed": True,
                    "reason": f"{type(exc).__name__}: {exc} (state {d.state.value}: {cause})",
                }
            out.append(result)
            if result.get("failed"):
                print(f"seed {seed} target {target}: {result['reason']}", file=sys.stderr)
                # A failure is a result: recover as a clinician would, go on.
                calibrated = await _recover(d, seed, calibration_failures)
        fps = d.vision.health()["fps_hz"] if d.vision else 0.0
        for o in out:
            o["camera_fps"] = fps
    finally:
        cpu.end()
        lag_task.cancel()
        # How late the simulated MCU's own clock ran: a STATE timeout the daemon reported
        # is the simulator's (a real MCU never stalls) when this is near it.
        if d.sim is not None and d.sim.client is not None:
            try:
                clock_gaps_ms.append(float((await d.sim.client.truth())["mcu_clock_gap_max_ms"]))
            except (SimError, OSError) as exc:
                faults.append(f"seed {seed}: simulator truth unreadable: {exc}")
        await d.stop()
        faults += [f"seed {seed}: {f}" for f in simrun.fault_reasons(cfg.journal.path)]
    return out


def _row(
    results: list[list[dict[str, Any]]], targets: list[tuple[float, float, float]]
) -> dict[str, Any]:
    """The figures of one row (one model of the robots) over its repetitions."""
    per_target = []
    all_err: list[float] = []
    naive: list[float] = []
    for i, t in enumerate(targets):
        done = [rep[i] for rep in results if rep[i]["reachable"] and not rep[i].get("failed")]
        errs = [o["error_mm"] for o in done]
        naive += [o["naive_rounding_tip_error_mm"] for o in done]
        all_err += errs
        per_target.append(
            {
                "target_mm": list(t),
                "reached": len(errs),
                "mean_error_mm": float(np.mean(errs)) if errs else None,
                "max_error_mm": float(np.max(errs)) if errs else None,
                "positioning_s_mean": _mean([o["positioning_s"] for o in done]),
                "positioning_bound_s_mean": _mean([o["positioning_bound_s"] for o in done]),
            }
        )
    done_all = [o for rep in results for o in rep if "error_mm" in o]
    pos = [o["positioning_s"] for o in done_all]
    failures = [o["reason"] for rep in results for o in rep if o.get("failed")]
    inside = [o["error_mm"] <= o["tip_error_bound_95_mm"] for o in done_all]
    depth_err = [o["depth_error_mm"] for o in done_all if o.get("depth_error_mm") is not None]
    return {
        # The needle-hub marker's depth at the clinician's confirmation against the truth.
        "depth": {
            "measured": len(depth_err),
            "of": len(done_all),
            "not_measured": sorted(
                {str(o.get("depth_measure")) for o in done_all if o.get("depth_error_mm") is None}
            ),
            "mean_error_mm": _mean(depth_err),
            "rms_error_mm": float(np.sqrt(np.mean(np.square(depth_err)))) if depth_err else None,
            "p95_abs_error_mm": float(np.percentile(np.abs(depth_err), 95)) if depth_err else None,
            "max_abs_error_mm": float(np.max(np.abs(depth_err))) if depth_err else None,
        },
        "insertions": len(all_err),
        # The guidance's 95 % bound held for this fraction of the insertions (target 0.95).
        "within_stated_bound_fraction": float(np.mean(inside)) if inside else None,
        "stated_bound_95_mm_mean": _mean([o["tip_error_bound_95_mm"] for o in done_all]),
        "mean_error_mm": _mean(all_err),
        "std_error_mm": float(np.std(all_err)) if all_err else None,
        "p95_error_mm": float(np.percentile(all_err, 95)) if all_err else None,
        "max_error_mm": float(np.max(all_err)) if all_err else None,
        "positioning_s": {
            "p50": float(np.percentile(pos, 50)) if pos else None,
            "p95": float(np.percentile(pos, 95)) if pos else None,
        },
        "positioning_over_bound_p95": float(
            np.percentile(
                [o["positioning_s"] / max(o["positioning_bound_s"], 1e-3) for o in done_all], 95
            )
        )
        if done_all
        else None,
        "per_target": per_target,
        "lost_steps_corrected": sum(o.get("corrected_steps", 0) for rep in results for o in rep),
        "positioning_failures": failures,
        "naive_mean_tip_error_mm": _mean(naive),
        "planned_step_aware_mean_tip_error_mm": _mean(
            [o["planned_tip_error_mm"] for o in done_all]
        ),
        # The tip error a needle without play would have (the planning model's line against
        # the true one, the plan's push): the model's share of mean_error_mm.
        "model_line_mean_tip_error_mm": _mean(
            [o["model_tip_error_mm"] for o in done_all if "model_tip_error_mm" in o]
        ),
        "guide_error_mm": [_guide_errors(rep) for rep in results],
    }


def _guide_errors(insertions: list[dict[str, Any]]) -> dict[str, Any]:
    """One robot's guide holes, true minus model (robot frame, mm), over its insertions: the
    mean (what one offset of the whole guide would explain: a translation the markers cannot
    see, or a zero) and the RMS spread about it (what moves with the pose: a rotation)."""
    # The model line's truth gives both guides or neither (_model_line).
    done = [o for o in insertions if "error_mm" in o and "top_guide_error_mm" in o]
    out: dict[str, Any] = {"insertions": len(done)}
    if not done:
        return out
    for guide in ("top", "bottom"):
        v = np.array([o[f"{guide}_guide_error_mm"] for o in done])
        mean = v.mean(axis=0)
        out[guide] = {
            "mean_mm": [round(float(x), 3) for x in mean],
            "spread_rms_mm": round(float(np.sqrt(np.mean(np.sum((v - mean) ** 2, axis=1)))), 3),
        }
    return out


def _with_hand(cfg: Any, speed_mm_s: float) -> Any:
    """``cfg`` with the simulated hand pushing at ``speed_mm_s``."""
    needle = cfg.sim.needle.model_copy(update={"hand_speed_mm_s": speed_mm_s})
    return cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"needle": needle})})


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


async def _main(args: argparse.Namespace) -> dict[str, Any]:
    simrun.quiet()
    targets = target_grid(args.depth_mm)[: args.targets]
    rows = asbuilt.parse_rows("needled bench targets", args.rows)
    lag = simrun.LagRecorder()
    results: dict[str, list[list[dict[str, Any]]]] = {r: [] for r in rows}
    calibration_failures: list[str] = []
    learn_failures: list[str] = []
    faults: list[str] = []
    clock_gaps_ms: list[float] = []
    cpu = simrun.CpuMeter()
    with simrun.temp_dir() as tmp, simrun.BusyLoad(args.busy):
        for r in range(args.repetitions):
            seed = args.seed + r
            nominal, ours = (
                _with_hand(c, args.hand_speed_mm_s) for c in asbuilt.configs(seed, Path(tmp))
            )
            for row in rows:
                cfg = nominal
                if row == "ours":
                    cfg = ours
                    if not await asbuilt.learn_as_a_user(seed, Path(tmp), learn_failures):
                        continue
                rep = await _repetition(
                    cfg, seed, targets, lag, calibration_failures, cpu, faults, clock_gaps_ms
                )
                results[row].append(rep)
                # Partial results survive an interrupted run.
                print(
                    json.dumps({"repetition": r, "row": row, "results": rep}),
                    file=sys.stderr,
                    flush=True,
                )
            if not args.json:
                print(f"repetition {r + 1}/{args.repetitions} done", file=sys.stderr)
    figures = {row: _row(res, targets) for row, res in results.items()}
    main_row = figures[rows[-1]]
    every = [o for res in results.values() for rep in res for o in rep]
    return {
        "targets": len(targets),
        "repetitions": args.repetitions,
        "depth_mm": args.depth_mm,
        "row": rows[-1],
        **{
            k: main_row[k]
            for k in (
                "mean_error_mm",
                "std_error_mm",
                "p95_error_mm",
                "max_error_mm",
                "within_stated_bound_fraction",
            )
        },
        "per_target": main_row["per_target"],
        "positioning_s": main_row["positioning_s"],
        "depth": main_row["depth"],
        "hand_speed_mm_s": args.hand_speed_mm_s,
        "rows": {row: {"model": asbuilt.ROWS[row], **f} for row, f in figures.items()},
        "error_model": asbuilt.error_model(simrun.bench_config(args.seed, Path(tmp))),
        "loop_lag_p99_ms": simrun.pct(lag.samples_ms, 99),
        "loop_lag_max_ms": max(lag.samples_ms),
        "faults": faults,
        "sim_mcu_clock_gap_max_ms": max(clock_gaps_ms, default=None),
        "busy_loops": args.busy,
        **cpu.figures(),
        "camera_fps_mean": float(np.mean([o["camera_fps"] for o in every])) if every else 0.0,
        "lost_steps_corrected": main_row["lost_steps_corrected"],
        "positioning_failures": main_row["positioning_failures"],
        "calibration_failures": calibration_failures,
        "learn_failures": learn_failures,
        "baseline": {
            "name": "same plans with every joint rounded to its nearest step (tip error "
            "of the plan alone, before needle play and hand depth error)",
            "mean_tip_error_mm": main_row["naive_mean_tip_error_mm"],
            "planned_step_aware_mean_tip_error_mm": main_row[
                "planned_step_aware_mean_tip_error_mm"
            ],
        },
        "thesis_reported": "mean error 1-3 mm per target, up to 4-5 mm",
    }


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="needled bench targets", description=__doc__)
    ap.add_argument("--repetitions", type=int, default=10)
    ap.add_argument("--targets", type=int, default=14)
    ap.add_argument("--depth-mm", type=float, default=40.0)
    ap.add_argument("--seed", type=int, default=2000)
    ap.add_argument("--json", action="store_true")
    ap.add_argument(
        "--busy", type=int, default=0, help="busy-loop processes competing for the CPU meanwhile"
    )
    ap.add_argument(
        "--hand-speed-mm-s",
        type=float,
        default=40.0,
        help="how fast the simulated hand pushes the needle (a clinician: ~5-10; faster "
        "keeps the bench short, the camera's depth is read once the push has settled)",
    )
    ap.add_argument(
        "--rows",
        default="nominal,ours",
        help="models of each robot, same robots: nominal (URDF as given), ours (learned)",
    )
    args = ap.parse_args(argv)
    out = asyncio.run(_main(args))
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
