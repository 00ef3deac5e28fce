"""``needled bench abuse --json``: the daemon under a crowd and a flood (issue 14's figures).

One simulated daemon (the shipped config: camera at 30 fps, link at 50 Hz), idle (no task
moves the robot). From a separate process, as clients on the network would be:

- ``rest_clients`` (default 50) HTTP clients polling what a panel polls (status, procedure,
  journal, insertion) as fast as they are answered, or ``--client-rate-hz`` each (the
  issue's 50 clients were served 110-170 requests a second: ~3 Hz each);
- in the ``flood`` phase, also ``igtl_connections`` (default 1,100) OpenIGTLink connections
  opened and held idle (the server keeps its ``[igtl] max_connections`` and closes the rest);
- throughout, from a process of its own (so its timing is the daemon's, not a busy client
  loop's), a STOP (POST /api/v1/stop, no token) every 0.5 s, timed to its answer, then a
  reset by the clinician's token; that process's HTTP client is warmed by one untimed
  request first.

Figures per phase: REST STOP latency (p50, p99, max), the control loop's lag (every sample,
p50/p99/max) and the API's own loop's beside it (``[api] own_loop``: where the crowd is
served), requests served per second, and any FAULT (an idle robot must have none).
The ``crowd`` phase (REST clients only) is the baseline beside ``flood``, same process.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any

import httpx

from needled import config
from needled.bench import simrun
from needled.daemon import Daemon
from needled.procedure.machine import State

POLLED = ("/api/v1/status", "/api/v1/procedure", "/api/v1/journal?limit=50", "/api/v1/insertion")
PLANNER = simrun.PLANNER
CLINICIAN = {"Authorization": "Bearer clinician-dev"}
STOP_EVERY_S = 0.5


def abuse_config(seed: int, folder: Path, max_concurrent: int | None = None) -> config.Config:
    cfg = simrun.bench_config(seed, folder)
    api = cfg.api
    if max_concurrent is not None:
        api = api.model_copy(update={"max_concurrent_requests": max_concurrent})
    igtl = cfg.igtl.model_copy(update={"enabled": True, "port": 0})
    return cfg.model_copy(update={"igtl": igtl, "api": api})


# ------------------------------------------------------------------- the clients' process
async def _poller(base: str, stop_at: float, served: list[int], rate_hz: float) -> None:
    async with httpx.AsyncClient(base_url=base, timeout=10.0, headers=PLANNER) as c:
        k = 0
        due = time.monotonic()
        while time.monotonic() < stop_at:
            if rate_hz > 0:  # a panel's pace, not as fast as answered
                await asyncio.sleep(max(due - time.monotonic(), 0.0))
                due = max(due + 1.0 / rate_hz, time.monotonic())
            try:
                r = await c.get(POLLED[k % len(POLLED)])
                if r.status_code < 500:
                    served[0] += 1
            except httpx.HTTPError:
                served[1] += 1
            k += 1


async def _stopper(base: str, stop_at: float, stops_ms: list[float], errors: list[str]) -> None:
    # A first request warms this process's own code (httpx, httpcore, anyio: 107-120 ms on
    # the first request of a process, measured): timed, it was every phase's slowest STOP,
    # and with ~23 STOPs a phase, its p99. On a connection of its own, so the first timed
    # STOP still opens one (accepted under the load), as a planning client's would.
    async with httpx.AsyncClient(base_url=base, timeout=10.0) as warm:
        try:
            await warm.get("/api/v1/health")
        except httpx.HTTPError as exc:
            errors.append(f"warm-up failed: {exc!r}")
    async with httpx.AsyncClient(base_url=base, timeout=10.0) as c:
        while time.monotonic() < stop_at:
            t0 = time.perf_counter()
            try:
                r = await c.post("/api/v1/stop", json={"reason": "bench abuse"})
                if r.status_code == 200 and r.json()["state"] == "ESTOP":
                    stops_ms.append((time.perf_counter() - t0) * 1000.0)
                else:
                    errors.append(f"STOP answered {r.status_code}: {r.text[:120]}")
                await c.post("/api/v1/reset", headers=CLINICIAN)
            except httpx.HTTPError as exc:
                errors.append(f"STOP failed: {exc!r}")
            await asyncio.sleep(STOP_EVERY_S)


def _flood(port: int, n: int) -> list[socket.socket]:
    """``n`` OpenIGTLink connections, held open and silent; refused ones count too."""
    held = []
    for _ in range(n):
        s = socket.socket()
        s.setblocking(False)
        try:
            s.connect_ex(("127.0.0.1", port))
            held.append(s)
        except OSError:  # out of descriptors on this side: that is as many as it can hold
            s.close()
            break
    return held


async def _crowd(spec: dict[str, Any]) -> dict[str, Any]:
    stop_at = time.monotonic() + spec["duration_s"]
    held = _flood(spec["igtl_port"], spec["igtl_connections"]) if spec["igtl_connections"] else []
    served = [0, 0]
    t0 = time.monotonic()
    await asyncio.gather(
        *(
            _poller(spec["base"], stop_at, served, spec["client_rate_hz"])
            for _ in range(spec["rest_clients"])
        )
    )
    elapsed_s = max(time.monotonic() - t0, 1e-9)
    for s in held:
        s.close()
    return {
        "requests_per_s": round(served[0] / elapsed_s, 1),
        "request_errors": served[1],
        "igtl_connections_opened": len(held),
    }


async def _stops(spec: dict[str, Any]) -> dict[str, Any]:
    # Starts a moment after the crowd and ends before it: every STOP meets the full load.
    await asyncio.sleep(1.0)
    stops_ms: list[float] = []
    errors: list[str] = []
    await _stopper(spec["base"], time.monotonic() + spec["duration_s"] - 2.0, stops_ms, errors)
    return {"stops_ms": stops_ms, "stop_errors": errors[:10]}


def _client_process(role: str, spec: dict[str, Any], out: Any) -> None:
    """One client process: the crowd (its pollers, its flood), or the one who presses STOP
    (alone in its process, so its timing is the daemon's answer, not its own loop's)."""
    import resource

    # The attacker's own descriptors must not be what limits the flood.
    _soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 8192), hard))
    out.put((role, asyncio.run(_crowd(spec) if role == "crowd" else _stops(spec))))


# ------------------------------------------------------------------- the daemon's side
async def _phase(d: Daemon, name: str, args: argparse.Namespace) -> dict[str, Any]:
    assert d.igtl is not None
    spec = {
        "base": f"http://127.0.0.1:{d.api.port}",
        "igtl_port": d.igtl.port,
        "igtl_connections": args.igtl_connections if name == "flood" else 0,
        "rest_clients": args.rest_clients,
        "client_rate_hz": args.client_rate_hz,
        "duration_s": args.duration_s,
    }
    lag = simrun.LagRecorder()
    lag_task = asyncio.create_task(lag.run())
    # The API's own loop (needled/api/loops.py), where the crowd's requests are served.
    api_lag = simrun.LagRecorder()
    api_lag_run = (
        asyncio.run_coroutine_threadsafe(api_lag.run(), d.api.loop) if d.api.loop else None
    )
    refused0, faults0 = d.igtl.refused, len(d.faults)
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = [
        ctx.Process(target=_client_process, args=(role, spec, queue), daemon=True)
        for role in ("crowd", "stop")
    ]
    for p in procs:
        p.start()
    res: dict[str, Any] = {}
    try:
        for _ in procs:
            _role, part = await asyncio.to_thread(queue.get, True, args.duration_s + 120.0)
            res.update(part)
    finally:
        lag_task.cancel()
        if api_lag_run is not None:
            api_lag_run.cancel()
        for p in procs:
            await asyncio.to_thread(p.join, 10.0)
    stops = res.pop("stops_ms")
    faults = [f"{f.source}: {f.reason}" for f in d.faults[faults0:]]
    return {
        "stop_ms": simrun.percentiles(stops),
        "loop_lag_ms": simrun.percentiles(lag.samples_ms),
        "api_loop_lag_ms": (
            simrun.percentiles(api_lag.samples_ms)
            if api_lag_run is not None
            else "no loop of its own"
        ),
        "igtl_refused": d.igtl.refused - refused0,
        "igtl_held_by_server": len(d.igtl._clients),
        "faults": faults,
        "state_after": d.state,
        "load_avg_1min": round(os.getloadavg()[0], 2),
        **res,
    }


async def _daemon_phases(args: argparse.Namespace, own_loop: bool) -> tuple[dict[str, Any], int]:
    """The phases against one daemon, and the request limit it ran with."""
    out: dict[str, Any] = {"phases": {}, "failures": []}
    with simrun.temp_dir() as tmp:
        cfg = abuse_config(args.seed, Path(tmp), args.max_concurrent_requests)
        d = Daemon(
            cfg.model_copy(update={"api": cfg.api.model_copy(update={"own_loop": own_loop})})
        )
        await d.start()
        try:
            await simrun.wait_ready(d)
            for name in ("crowd", "flood"):
                try:
                    out["phases"][name] = await _phase(d, name, args)
                except Exception as exc:  # a failed phase is a result, not a crash
                    out["failures"].append(f"{name}: {exc!r}")
                if d.state == State.FAULT:
                    out["failures"].append(f"{name}: FAULT {d.service.machine.latched_reason}")
                    break
        finally:
            await d.stop()
    return out, d.cfg.api.max_concurrent_requests


async def _main(args: argparse.Namespace) -> dict[str, Any]:
    simrun.quiet()
    out, max_concurrent = await _daemon_phases(args, own_loop=True)
    if args.baseline:
        # The same crowd against HTTP served on the control loop itself, same process.
        base, _ = await _daemon_phases(args, own_loop=False)
        out["baseline_one_loop"] = {"phases": base["phases"], "failures": base["failures"]}
    out["setup"] = {
        "rest_clients": args.rest_clients,
        "client_rate_hz": args.client_rate_hz or "as fast as answered",
        "igtl_connections": args.igtl_connections,
        "duration_s": args.duration_s,
        "stop_every_s": STOP_EVERY_S,
        "max_concurrent_requests": max_concurrent,
        "cpus": os.cpu_count(),
        "clients": "the crowd in one spawned process, STOP in another (asyncio + httpx)",
    }
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="needled bench abuse", description=__doc__)
    ap.add_argument("--rest-clients", type=int, default=50)
    ap.add_argument(
        "--client-rate-hz",
        type=float,
        default=0.0,
        help="requests a second from each REST client (default 0: as fast as answered)",
    )
    ap.add_argument("--igtl-connections", type=int, default=1100)
    ap.add_argument("--duration-s", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=5000)
    ap.add_argument(
        "--max-concurrent-requests",
        type=int,
        default=None,
        help="[api] max_concurrent_requests for this run (default: the config's)",
    )
    ap.add_argument(
        "--baseline",
        action="store_true",
        help="then the same with HTTP on the control loop ([api] own_loop = false)",
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out = asyncio.run(_main(args))
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))
    return 0 if out["phases"] and not out["failures"] else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
