"""``needled bench planning``: what a planning system waits for, REST submission to plan.

A calibrated simulated daemon on the shipped config (camera at 30 fps, link at 50 Hz, every
simulator error on). A client in a process of its own POSTs ``/api/v1/targets`` with seeded
random targets in and around the workspace (|x|, |y| <= 25 mm, 20-70 mm deep), every other
one with an entry point (a fixed line) and the rest target-only (the planner picks the
line), and cancels each reachable plan before the next; each request is timed from sending
to the parsed plan. Rows: ``nominal`` (the URDF as given: the closed form and the step
planner) and ``ours`` (the identified robot: the compensated planner's extra rounds), same
robot, same requests. Unreachable answers are timed too: the planner did the work.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import sys
import time
from pathlib import Path
from typing import Any

import httpx

from needled.bench import asbuilt, clientproc, simrun
from needled.daemon import Daemon

PLANNER = simrun.PLANNER
WARMUP = 5


async def _planner(spec: dict[str, Any]) -> dict[str, Any]:
    rng = random.Random(spec["seed"])
    latency_ms: list[float] = []
    server_ms: list[float] = []
    kinds: list[str] = []
    reachable = 0
    errors: list[str] = []
    async with httpx.AsyncClient(base_url=spec["base"], timeout=30.0, headers=PLANNER) as c:
        for k in range(WARMUP + spec["requests"]):
            t = [rng.uniform(-25, 25), rng.uniform(-25, 25), rng.uniform(-70, -20)]
            body: dict[str, Any] = {"frame": "robot", "target_mm": t}
            if k % 2:
                body["entry_mm"] = [t[0] + rng.uniform(-10, 10), t[1] + rng.uniform(-10, 10), 0]
            t0 = time.perf_counter()
            r = await c.post("/api/v1/targets", json=body)
            elapsed_ms = (time.perf_counter() - t0) * 1000.0
            if r.status_code != 200:
                errors.append(f"target {k}: {r.status_code} {r.text[:160]}")
                continue
            plan = r.json()
            if k >= WARMUP:
                latency_ms.append(elapsed_ms)
                server = _server_ms(r.headers.get("server-timing", ""))
                if server is not None:
                    server_ms.append(server)
                kinds.append("line" if "entry_mm" in body else "target_only")
                reachable += bool(plan["reachable"])
            if plan["reachable"]:
                rc = await c.post(f"/api/v1/plans/{plan['plan_id']}/cancel")
                if rc.status_code != 200:
                    errors.append(f"cancel {k}: {rc.status_code} {rc.text[:160]}")
                    break  # the daemon is not READY: the next plan would be refused
    return {
        "latency_ms": latency_ms,
        "server_ms": server_ms,
        "kinds": kinds,
        "reachable": reachable,
        "errors": errors,
    }


def _server_ms(header: str) -> float | None:
    """The daemon's own time from its ``Server-Timing: plan;dur=<ms>`` header (None if none)."""
    for part in header.split(";"):
        if part.strip().startswith("dur="):
            return float(part.strip()[4:])
    return None


async def _row(cfg: Any, seed: int, requests: int) -> dict[str, Any]:
    d = Daemon(cfg)
    await d.start()
    lag = simrun.LagRecorder()
    try:
        await simrun.calibrate(d)
        lag_task = asyncio.get_running_loop().create_task(lag.run())
        spec = {"base": f"http://127.0.0.1:{d.api.port}", "requests": requests, "seed": seed}
        res = await clientproc.run_client(_planner, spec, timeout_s=60.0 + requests)
        lag_task.cancel()
    finally:
        await d.stop()
    if "client_error" in res:
        return {"failures": [res["client_error"]]}
    lat, kinds = res["latency_ms"], res["kinds"]
    return {
        "requests": len(lat),
        "reachable": res["reachable"],
        "latency_ms": simrun.percentiles(lat),
        # With an entry point the line is fixed; target-only, the planner searches the
        # family of lines through the target.
        "by_request": {
            k: simrun.percentiles([x for x, kk in zip(lat, kinds, strict=True) if kk == k])
            for k in ("line", "target_only")
        },
        # The same requests as the daemon timed them (its Server-Timing header): what the
        # client's latency holds beyond it is the loopback and the client process waiting
        # for a CPU (here beside the simulator's camera renderer, on the cart hardware).
        "server_ms": simrun.percentiles(res["server_ms"]),
        "loop_lag_p99_ms": round(simrun.pct(lag.samples_ms, 99), 2),
        "failures": res["errors"][:10],
        "faults": simrun.fault_reasons(cfg.journal.path),
    }


async def _main(args: argparse.Namespace) -> dict[str, Any]:
    simrun.quiet()
    rows = asbuilt.parse_rows("needled bench planning", args.rows)
    out: dict[str, Any] = {"rows": {}}
    with simrun.temp_dir() as tmp, simrun.BusyLoad(args.busy):
        nominal, ours = asbuilt.configs(args.seed, Path(tmp))
        for row in rows:
            try:
                if row == "ours":
                    await asbuilt.learn(args.seed, Path(tmp))
                cfg = ours if row == "ours" else nominal
                figures = await _row(cfg, args.seed, args.requests)
            except Exception as exc:  # a failed row is a result, not a crash
                figures = {"failures": [f"{type(exc).__name__}: {exc}"]}
            out["rows"][row] = {"model": asbuilt.ROWS[row], **figures}
        out["error_model"] = asbuilt.error_model(nominal)
    out["setup"] = {
        "seed": args.seed,
        "busy_loops": args.busy,
        "client": "one spawned process (asyncio + httpx), one request at a time",
        "targets": "|x|,|y| <= 25 mm, 20-70 mm deep; every other one with an entry point",
    }
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="needled bench planning", description=__doc__)
    ap.add_argument("--requests", type=int, default=200)
    ap.add_argument("--seed", type=int, default=4300)
    ap.add_argument("--rows", default="nominal,ours", help="nominal, ours (see bench targets)")
    ap.add_argument("--busy", type=int, default=0, help="busy-loop processes meanwhile")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out = asyncio.run(_main(args))
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))
    return 0 if all("latency_ms" in r for r in out["rows"].values()) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
