"""``needled bench ire --json``: multi-electrode IRE plans, run to the end against simulator
truth on one as-built simulated robot (the URDF as given), calibrated through the daemon.

``--plans`` (10) random sets, seeded: 2-6 electrodes (pair, triangle, square, pentagon,
hexagon) 10-20 mm apart, turned at random about the axis; or with ``--rows``, rows of 2-4
along the guide carriages' travel 15-20 mm apart: what this frame allows, as the polygons'
refusals show. A centre 30-50 mm deep; parallel.
Each set is laid out and checked by the daemon; a feasible one is positioned electrode by
electrode as a clinician would (next, approve, position, insert by the simulated hand, let
go of), then every electrode is taken out. Reported per plan and in all:

- whether it was feasible (else the daemon's reasons) and completed (else why);
- the true spacing error (mm): for each pair of neighbours, the distance between the true
  tips (simulator truth) against the planned one;
- the true tip errors (mm) against each electrode's target;
- the closest any part of the robot came to an electrode in the patient during the moves
  (mm), from the MCU's reported steps on our model (not the simulator's truth), beside the
  clearance; the guides drawing away from the electrode they let go of are not counted.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from needled.bench import simrun
from needled.daemon import Daemon
from needled.kinematics.obstacles import ObstacleField
from needled.motion.controller import MotionError
from needled.procedure.clearance import HOLDERS
from needled.procedure.electrodes import PATTERN_SIZES
from needled.procedure.errors import RequestError
from needled.procedure.machine import State, WrongState

PATTERNS = {n: p for p, n in PATTERN_SIZES.items()}
# The longest row the generator draws (mm): the top slider's travel, +-31.25 mm, less 5 mm
# each side for the needle's tilt and 1.25 for the as-built robot's spread.
ROW_LENGTH_MM = 50.0


def random_sets(seed: int, n: int, rows: bool) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        # Rows: within what this frame allows (the polygons' refusals say why): 2-4 along
        # the carriages' travel (62 mm), 15-20 mm apart (a carriage is 20 mm long).
        count = int(rng.integers(2, 5) if rows else rng.integers(2, 7))
        shape: dict[str, Any] = (
            {"pattern": "row", "count": count} if rows else {"pattern": PATTERNS[count]}
        )
        # A row lies within the top slider's travel (+-31.25 mm, 5 kept for the tilt, 1.25
        # for the as-built): its length at most ROW_LENGTH_MM, so 4 are at most 16.7 mm
        # apart; drawn 15-20 regardless, a 59 mm row of 4 needed the slider at 34.6 mm,
        # which the daemon rightly refused (seed 5100). Its centre where the whole row fits.
        spacing_mm = (
            float(rng.uniform(15, min(20.0, ROW_LENGTH_MM / (count - 1))))
            if rows
            else float(rng.uniform(10, 20))
        )
        half_row_mm = (count - 1) * spacing_mm / 2.0
        reach_mm = min(15.0, max(0.0, ROW_LENGTH_MM / 2.0 - half_row_mm)) if rows else 15.0
        out.append(
            {
                "frame": "robot",
                **shape,
                "centre_mm": [
                    float(rng.uniform(-15, 15)),
                    float(rng.uniform(-reach_mm, reach_mm)),
                    float(rng.uniform(-50, -30)),
                ],
                "spacing_mm": spacing_mm,
                "orientation_deg": 0.0 if rows else float(rng.uniform(-180, 180)),
            }
        )
    return out


class ClearanceWatch:
    """The closest the robot comes to the electrodes in the patient while it moves."""

    def __init__(self, d: Daemon) -> None:
        self.d = d
        self.min_mm: float | None = None
        self.samples = 0

    async def run(self) -> None:
        d, svc = self.d, self.d.service
        field: ObstacleField | None = None
        while True:
            await asyncio.sleep(0.05)
            inside = tuple(svc.in_patient.electrodes)
            if d.state != State.POSITIONING or not inside:
                continue
            model = d.kinematics.model
            assert model is not None
            if field is None or field.electrodes != inside:
                field = ObstacleField(model, inside, svc.cfg.electrode_clearance_mm, HOLDERS)
            steps = svc.controller.reported_steps
            if not steps:
                continue
            q = svc.clearance.q_at_skin(d.kinematics.steps.steps_to_joints(steps))  # type: ignore[union-attr]
            if q is None:
                continue
            dist = field.distances_m(q) * 1000.0
            departing = svc.in_patient.departing
            counted = [
                x
                for x, (e, p) in zip(dist, field.pairs(), strict=True)
                if not (e == departing and p in HOLDERS)
            ]
            if counted:
                self.samples += 1
                low = float(min(counted))
                self.min_mm = low if self.min_mm is None else min(self.min_mm, low)


async def _electrode(d: Daemon, set_id: str) -> dict[str, Any]:
    svc = d.service
    plan = await svc.electrode_sets.next(set_id, "bench")
    if not plan.reachable:
        return {"name": plan.electrode, "failed": True, "reason": plan.step_plan.reason}
    await svc.approve(plan.plan_id, "bench")
    state = await simrun.wait_state(d, State.POSITIONING, 120.0)
    if state != State.POSITIONED:
        why = svc.machine.latched_reason or "no latched cause"
        return {"name": plan.electrode, "failed": True, "reason": f"{state.value}: {why}"}
    legs = len(svc.last_position.legs) if svc.last_position is not None else 0
    await svc.insertion("start", "bench")
    await svc.insertion("complete", "bench")
    truth = svc.insert.true_tip_mm
    if truth is None:
        raise RuntimeError("inserted without a true tip")
    await svc.insertion("release", "bench")
    target = np.asarray(plan.target_robot_mm)
    return {
        "name": plan.electrode,
        "target_mm": target.tolist(),
        "true_tip_mm": list(truth),
        "tip_error_mm": float(np.linalg.norm(np.asarray(truth) - target)),
        "legs": legs,  # channels moved alone first, leaving the electrode before
    }


def _spacing_errors(done: list[dict[str, Any]], spacing_mm: float) -> list[float]:
    """Per neighbouring pair (planned distance within 1.5 x the spacing): true distance
    against planned distance (mm)."""
    out = []
    for i in range(len(done)):
        for j in range(i + 1, len(done)):
            planned = float(np.linalg.norm(np.subtract(done[i]["target_mm"], done[j]["target_mm"])))
            if planned <= 1.5 * spacing_mm:
                true = float(
                    np.linalg.norm(np.subtract(done[i]["true_tip_mm"], done[j]["true_tip_mm"]))
                )
                out.append(abs(true - planned))
    return out


async def _recover(d: Daemon) -> str | None:
    """After a failure: reset, take out what is in, recalibrate if needed. None when ready."""
    try:
        await simrun.clear_procedure(d)
        await d.service.electrodes_removed("bench")
        if d.state == State.UNCALIBRATED:
            await simrun.calibrate(d)
    except (WrongState, RequestError, MotionError, RuntimeError) as exc:
        return f"recovery failed in {d.state.value}: {exc}"
    return None


async def _one_set(d: Daemon, request: dict[str, Any]) -> dict[str, Any]:
    svc = d.service
    body = dict(request)
    frame = body.pop("frame")
    centre = tuple(body.pop("centre_mm"))
    checked = await svc.electrode_sets.create(frame, "bench", centre_mm=centre, **body)
    row: dict[str, Any] = {"request": request, "feasible": checked["feasible"]}
    if not checked["feasible"]:
        return {**row, "completed": False, "reasons": checked["reasons"]}
    done: list[dict[str, Any]] = []
    for _ in checked["electrodes"]:
        try:
            e = await _electrode(d, checked["set_id"])
        except (WrongState, RequestError, MotionError, RuntimeError, TimeoutError) as exc:
            cause = svc.machine.latched_reason or "no latched cause"
            e = {
                "failed": True,
                "reason": f"{type(exc).__name__}: {exc} ({d.state.value}: {cause})",
            }
        if e.get("failed"):
            why = await _recover(d)
            return {
                **row,
                "completed": False,
                "inserted_before_failure": len(done),
                "failed_electrode": e.get("name"),
                "reasons": [e["reason"]] + ([why] if why else []),
            }
        done.append(e)
    await svc.electrodes_removed("bench")  # the treatment over: all taken out
    return {
        **row,
        "completed": True,
        "electrodes": done,
        "spacing_errors_mm": _spacing_errors(done, request["spacing_mm"]),
    }


def _mean(xs: list[float]) -> float | None:
    return float(np.mean(xs)) if xs else None


async def _main(args: argparse.Namespace) -> dict[str, Any]:
    simrun.quiet()
    results = []
    with simrun.temp_dir() as tmp, simrun.BusyLoad(args.busy):
        cfg = simrun.bench_config(args.seed, Path(tmp))
        d = Daemon(cfg)
        await d.start()
        watch = ClearanceWatch(d)
        watching = asyncio.get_running_loop().create_task(watch.run())
        try:
            await simrun.calibrate(d)
            for k, request in enumerate(random_sets(args.seed, args.plans, args.rows)):
                results.append(await _one_set(d, request))
                print(f"plan {k + 1}/{args.plans}: {json.dumps(results[-1])}", file=sys.stderr)
        finally:
            watching.cancel()
            await d.stop()
    done = [r for r in results if r["completed"]]
    spacing = [x for r in done for x in r["spacing_errors_mm"]]
    tips = [e["tip_error_mm"] for r in done for e in r["electrodes"]]
    return {
        "plans": len(results),
        "feasible": sum(r["feasible"] for r in results),
        "completed": len(done),
        "spacing_error_mean_mm": _mean(spacing),
        "spacing_error_max_mm": max(spacing) if spacing else None,
        "tip_error_mean_mm": _mean(tips),
        "tip_error_max_mm": max(tips) if tips else None,
        "electrodes_inserted": len(tips),
        "moves_with_a_first_leg": sum(e["legs"] > 0 for r in done for e in r["electrodes"]),
        "closest_to_an_inserted_electrode_mm": watch.min_mm,
        "clearance_mm": cfg.procedure.electrode_clearance_mm,
        "clearance_samples": watch.samples,
        "per_plan": results,
        "seed": args.seed,
        "busy_loops": args.busy,
        "patterns": "rows" if args.rows else "polygons",
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="needled bench ire", description=__doc__)
    ap.add_argument("--plans", type=int, default=10)
    ap.add_argument("--seed", type=int, default=5100)
    ap.add_argument(
        "--rows", action="store_true", help="rows of 2-4 instead of the polygons (pair ... hexagon)"
    )
    ap.add_argument("--busy", type=int, default=0, help="busy-loop processes meanwhile")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out = asyncio.run(_main(args))
    print(json.dumps(out, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
