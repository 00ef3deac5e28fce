"""``needled bench calibration --json --runs 20``: zeroing accuracy against simulator truth.

Each run is a fresh simulated robot (new seed: new power-up position of every motor, new
coupled mismatch, new tooth offsets) with every error of the default config on, calibrated
through the daemon exactly as a clinician's request would. The error is the host's joint
value minus the true one after calibration. Beside it, from the same runs: the thesis's
policy of taking the whole step nearest the zero as the zero (no fraction of a step).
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

from needled.bench import asbuilt, simrun
from needled.daemon import Daemon


async def _run(
    cfg: Any, seed: int, lag: simrun.LagRecorder, cpu: simrun.CpuMeter, faults: list[str]
) -> dict[str, Any]:
    d = Daemon(cfg)
    await d.start()
    lag_task = asyncio.get_running_loop().create_task(lag.run())
    cpu.begin(d)
    try:
        t0 = time.monotonic()
        await simrun.calibrate(d)
        duration = time.monotonic() - t0
        cpu.end()
        lag_task.cancel()
        errors = await simrun.calibration_errors(d)
        assert d.sim is not None and d.sim.client is not None
        units = (await d.sim.client.truth())["units"]
        result = d.service.calibration
        assert result is not None
        # Thesis policy on the same run: the zero is the whole step nearest the camera's
        # zero reading (the fraction of a step the host keeps is dropped), so its error is
        # ours plus that fraction.
        steps = d.service.controller.steps
        baseline = {}
        for joint, z in result.zeros.items():
            spec = steps.channels[z.channel]
            kept = spec.zero_offset_steps - round(spec.zero_offset_steps)
            baseline[joint] = errors[joint] + spec.sign * spec.step * kept
        return {
            "seed": seed,
            "errors": errors,
            "baseline": baseline,
            "duration_s": duration,
            "travel_bound_s": result.travel_bound_s,
            "units": units,
        }
    finally:
        lag_task.cancel()
        await d.stop()
        faults += [f"seed {seed}: {f}" for f in simrun.fault_reasons(cfg.journal.path)]


def _figures(runs: list[dict[str, Any]], key: str) -> dict[str, float]:
    trans = [abs(r[key][j]) * 1e3 for r in runs for j in r[key] if r["units"][j] == "m"]
    rot = [abs(math.degrees(r[key][j])) for r in runs for j in r[key] if r["units"][j] == "rad"]
    return {
        "translation_mean_error_mm": sum(trans) / len(trans),
        "translation_max_error_mm": max(trans),
        "rotation_mean_error_deg": sum(rot) / len(rot),
        "rotation_max_error_deg": max(rot),
    }


def _row(runs: list[dict[str, Any]], failures: list[str]) -> dict[str, Any]:
    if not runs:
        return {"runs": 0, "failures": failures}
    per_joint = {
        j: {
            "mean_abs_error": sum(abs(r["errors"][j]) for r in runs) / len(runs),
            "unit": runs[0]["units"][j],
        }
        for j in runs[0]["errors"]
    }
    return {
        "runs": len(runs),
        **_figures(runs, "errors"),
        "failures": failures,
        "per_joint": per_joint,
        "mean_duration_s": sum(r["duration_s"] for r in runs) / len(runs),
        # The least time the travel each calibration needed could take (all channels at once,
        # at the move rate), and how far we are from it.
        "mean_travel_bound_s": sum(r["travel_bound_s"] for r in runs) / len(runs),
        "duration_over_bound": {
            "mean": sum(r["duration_s"] / r["travel_bound_s"] for r in runs) / len(runs),
            "max": max(r["duration_s"] / r["travel_bound_s"] for r in runs),
        },
        "baseline": {
            "name": "thesis policy: zero = the whole step nearest the zero reading",
            **_figures(runs, "baseline"),
        },
    }


async def _main(args: argparse.Namespace) -> dict[str, Any]:
    simrun.quiet()
    rows = asbuilt.parse_rows("needled bench calibration", args.rows)
    runs: dict[str, list[dict[str, Any]]] = {r: [] for r in rows}
    failures: dict[str, list[str]] = {r: [] for r in rows}
    faults: list[str] = []
    learn_failures: list[str] = []
    lag = simrun.LagRecorder()
    cpu = simrun.CpuMeter()
    with simrun.temp_dir() as tmp, simrun.BusyLoad(args.busy):
        for i in range(args.runs):
            seed = args.seed + i
            nominal, ours = asbuilt.configs(seed, Path(tmp))
            for row in rows:
                learned = row != "ours" or await asbuilt.learn_as_a_user(
                    seed, Path(tmp), learn_failures
                )
                if not learned:
                    failures[row].append(f"seed {seed}: not learned (learn_failures)")
                    continue
                try:
                    cfg = ours if row == "ours" else nominal
                    runs[row].append(await _run(cfg, seed, lag, cpu, faults))
                except Exception as exc:  # a failed calibration is a result, not a crash
                    failures[row].append(f"seed {seed}: {exc}")
            if not args.json:
                print(f"run {i + 1}/{args.runs} done", file=sys.stderr)
        error_model = asbuilt.error_model(simrun.bench_config(args.seed, Path(tmp)))
    figures = {row: {"model": asbuilt.ROWS[row], **_row(runs[row], failures[row])} for row in rows}
    main_row = figures[rows[-1]]
    if not main_row.get("runs"):
        return {
            "runs": 0,
            "failures": main_row["failures"],
            "rows": figures,
            "learn_failures": learn_failures,
        }
    return {
        **main_row,
        "row": rows[-1],
        "rows": figures,
        "error_model": error_model,
        "faults": faults,
        "learn_failures": learn_failures,
        "busy_loops": args.busy,
        "loop_lag_p99_ms": round(simrun.pct(lag.samples_ms, 99), 2),
        "loop_lag_max_ms": round(max(lag.samples_ms, default=float("nan")), 2),
        **cpu.figures(),
        "thesis_reported": "calibration error 1-1.5 mm (std < 1 mm)",
    }


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="needled bench calibration", description=__doc__)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--json", action="store_true")
    ap.add_argument(
        "--busy", type=int, default=0, help="busy-loop processes competing for the CPU meanwhile"
    )
    ap.add_argument(
        "--rows",
        default="nominal,ours",
        help="models of each robot, same robots: nominal (URDF as given), ours (learned)",
    )
    args = ap.parse_args(argv)
    out = asyncio.run(_main(args))
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))
    return 0 if out.get("runs") else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
