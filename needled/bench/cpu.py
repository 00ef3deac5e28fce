"""``needled bench cpu``: the daemon's own CPU on the cart's shape of work, the simulator's
counted apart.

The shipped config: the camera at 30 fps through the whole vision pipeline, the MCU link
reporting at 50 Hz, the API up; a clinician panel's traffic from a client process of its
own (the annotated MJPEG stream at the panel's 5 fps, the procedure SSE stream held
open, ``/procedure`` and ``/status`` polled once a second, as static/panel.js does). The
daemon (this process: its loop and every thread of it) is measured over ``--duration-s`` of
wall time, as user + system CPU in % of one core; the simulator (robot, MCU firmware, camera
renderer: on the cart, hardware) by its own /proc figures. The robot is left as it powered
up (the camera and the link work the same in every state; a move adds the controller's
share, which ``bench targets`` and ``bench calibration`` report).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx

from needled.bench import clientproc, simrun
from needled.daemon import Daemon
from needled.motion.protocol_table import REPORT_PERIOD_MS

PLANNER = simrun.PLANNER
TOKEN = "planner-dev"


async def _mjpeg(c: httpx.AsyncClient, stop_at: float, seen: dict[str, int]) -> None:
    async with c.stream("GET", f"/api/v1/camera/stream.mjpeg?token={TOKEN}") as r:
        async for chunk in r.aiter_bytes():
            seen["mjpeg_bytes"] += len(chunk)
            seen["mjpeg_frames"] += chunk.count(b"Content-Type: image/jpeg")
            if time.monotonic() > stop_at:
                return


async def _sse(c: httpx.AsyncClient, stop_at: float, seen: dict[str, int]) -> None:
    async with c.stream("GET", f"/api/v1/events?topic=procedure&token={TOKEN}") as r:
        async for _line in r.aiter_lines():
            seen["sse_lines"] += 1
            if time.monotonic() > stop_at:
                return


async def _polls(c: httpx.AsyncClient, stop_at: float, seen: dict[str, int]) -> None:
    while time.monotonic() < stop_at:
        for path in ("/api/v1/procedure", "/api/v1/status"):
            r = await c.get(path)
            seen["polls_ok" if r.status_code == 200 else "polls_failed"] += 1
        await asyncio.sleep(1.0)


async def _panel(spec: dict[str, Any]) -> dict[str, Any]:
    stop_at = time.monotonic() + spec["duration_s"]
    seen = dict.fromkeys(
        ("mjpeg_bytes", "mjpeg_frames", "sse_lines", "polls_ok", "polls_failed"), 0
    )
    timeout = httpx.Timeout(10.0, read=None)
    async with httpx.AsyncClient(base_url=spec["base"], timeout=timeout, headers=PLANNER) as c:
        tasks = [_mjpeg(c, stop_at, seen), _sse(c, stop_at, seen), _polls(c, stop_at, seen)]
        runners = [asyncio.ensure_future(t) for t in tasks]
        try:
            # The SSE stream may stay silent: the panel's end is the clock, not the streams.
            await asyncio.wait(runners, timeout=spec["duration_s"] + 5.0)
        finally:
            for t in runners:
                t.cancel()
            await asyncio.gather(*runners, return_exceptions=True)
    return seen


def _memory_mib() -> dict[str, float]:
    """This process's resident memory now and at its peak (MiB), from /proc."""
    out: dict[str, float] = {}
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                out[key] = int(value.split()[0]) / 1024.0
    return {
        "daemon_rss_mib": round(out.get("VmRSS", float("nan")), 1),
        "daemon_peak_rss_mib": round(out.get("VmHWM", float("nan")), 1),
    }


def _thread_cpu_s() -> dict[str, float]:
    """User + system CPU seconds so far of each live thread of this process, by its Python
    name (threads of one name summed: an executor's workers share a prefix). The OS names
    them all after the process, so /proc alone cannot tell the vision thread from the loop."""
    out: dict[str, float] = {}
    for t in threading.enumerate():
        cpu_s = simrun.stat_cpu_s(f"/proc/self/task/{t.native_id}/stat")
        if cpu_s is None:
            continue  # ended meanwhile
        name = t.name.rstrip("0123456789_")  # "kinematics_0" and "kinematics_1" as one
        out[name] = out.get(name, 0.0) + cpu_s
    return out


def _thread_shares(
    before: dict[str, float], after: dict[str, float], wall_s: float, total_pct: float
) -> dict[str, float]:
    """Each thread's share of one core over the window, largest first; "other" is what the
    total holds beyond them (threads that ended meanwhile, and /proc's tick rounding)."""
    shares = {
        n: round(100.0 * (after[n] - before.get(n, 0.0)) / max(wall_s, 1e-9), 1) for n in after
    }
    shares = dict(sorted(((n, v) for n, v in shares.items() if v > 0), key=lambda x: -x[1]))
    shares["other"] = round(total_pct - sum(shares.values()), 1)
    return shares


def _frames(d: Daemon) -> int:
    """Frames the vision pipeline has processed so far (0 without a camera)."""
    p = d.vision.pipeline if d.vision is not None else None
    return p.status.frames if p is not None and p.status is not None else 0


async def _main(args: argparse.Namespace) -> dict[str, Any]:
    simrun.quiet()
    out: dict[str, Any] = {}
    with simrun.temp_dir() as tmp, simrun.BusyLoad(args.busy):
        cfg = simrun.bench_config(args.seed, Path(tmp))
        d = Daemon(cfg)
        await d.start()
        cpu = simrun.CpuMeter()
        lag = simrun.LagRecorder()
        try:
            await simrun.wait_ready(d)
            lag_task = asyncio.get_running_loop().create_task(lag.run())
            spec = {"base": f"http://127.0.0.1:{d.api.port}", "duration_s": args.duration_s}
            panel = asyncio.ensure_future(
                clientproc.run_client(_panel, spec, timeout_s=args.duration_s + 60.0)
            )
            await asyncio.sleep(2.0)  # the panel's streams open before the clock starts
            # Frames counted over the same window as the CPU: counted from readiness (2 s
            # earlier) they made 30 fps read as 31.7.
            frames0 = _frames(d)
            cpu.begin(d)
            threads0 = _thread_cpu_s()
            await asyncio.sleep(args.duration_s - 4.0)
            threads1 = _thread_cpu_s()
            cpu.end()
            frames = _frames(d) - frames0
            seen = await panel
            lag_task.cancel()
            figures = cpu.figures()
            out = {
                **figures,
                # Where the daemon's share goes: the vision thread, the control loop (the
                # main thread), the API's thread, the journal's writer, the planners.
                "daemon_threads_percent_of_one_core": _thread_shares(
                    threads0, threads1, cpu.wall_s, figures["daemon_cpu_percent_of_one_core"]
                ),
                "state": d.state.value,
                "camera_fps_processed": round(frames / max(cpu.wall_s, 1e-9), 1),
                "camera_fps_configured": cfg.sim.camera.fps_hz,
                "mcu_report_hz": round(1000.0 / REPORT_PERIOD_MS, 1),
                "panel": seen,
                "loop_lag_p99_ms": round(simrun.pct(lag.samples_ms, 99), 2),
                # The bench's own: the daemon runs in this process.
                **_memory_mib(),
            }
        finally:
            await d.stop()
        out["faults"] = simrun.fault_reasons(cfg.journal.path)
    out["setup"] = {
        "seed": args.seed,
        "duration_s": args.duration_s,
        "busy_loops": args.busy,
        "panel": "MJPEG + SSE + 1 Hz polls from one spawned process",
        "not_counted": "the simulator (its own process) and the panel client",
    }
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="needled bench cpu", description=__doc__)
    ap.add_argument("--duration-s", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=4400)
    ap.add_argument("--busy", type=int, default=0, help="busy-loop processes meanwhile")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.duration_s < 10.0:
        ap.error("--duration-s must be at least 10")
    out = asyncio.run(_main(args))
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))
    return 0 if "daemon_cpu_percent_of_one_core" in out else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
