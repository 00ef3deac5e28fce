"""``needled bench stop --json``: STOP from every interface, in every state that moves, at
every moment, measured against the simulator's true motors.

One simulated daemon (the shipped config, every simulator error on). Each trial starts what
moves the robot (a calibration, or a positioning to a random nearby target), waits for a
*moment* inside it, and sends a stop from one *interface*:

- moments: ``move`` (the MCU is stepping), ``command`` (a MOVE was just acknowledged: the
  next channels' MOVEs are still to go), ``camera`` (a camera measurement is being read),
  ``correction`` (positioning only: the SET_ZERO of a correction after lost steps, injected
  as a slip of the middle motor on its rack during the first move; the correction move
  follows it);
- interfaces: ``rest`` (POST /api/v1/stop, with or without a token), ``igtl`` (CMD STOP
  over OpenIGTLink), ``view`` (the 3D view's button, handed over from a thread as viser
  does), ``estop_input`` (the e-stop pin on the MCU), ``task_failure`` (a supervised task
  that raises: FAULT).

Figures: ``stop_ms`` from the request to the last true motor step after it (0 when no motor
stepped after the request), ``ack_ms`` from the request to its acknowledgment (REST answer,
OpenIGTLink STATUS, or the latched state for the others), and ``steps_after_stop``: valve
steps after the acknowledgment, over a watch window long enough for any task left running to
act. Baseline beside it, in the same process: ``controller.halt()`` called directly.
Failures are recorded with their cause; the run goes on.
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
import numpy as np

from needled import config
from needled.bench import simrun
from needled.bench.stop_moments import MOVE_STEPS, Moment, MomentMissed, Trial
from needled.daemon import Daemon
from needled.igtl import codec
from needled.procedure.errors import RequestError
from needled.procedure.machine import LATCHED, MOVING, State
from needled.sim.control import SimClient

INTERFACES = ("rest", "igtl", "view", "estop_input", "task_failure")
MOMENTS = {
    State.CALIBRATING: ("move", "command", "camera"),
    State.POSITIONING: ("move", "command", "camera", "correction"),
    State.IDENTIFYING: ("move", "command", "camera"),
}


def stop_config(seed: int, journal_dir: Path) -> config.Config:
    cfg = simrun.bench_config(seed, journal_dir)
    return cfg.model_copy(update={"igtl": config.IgtlConfig(host="127.0.0.1", port=0)})


class StopBench:
    def __init__(self, d: Daemon, rng: np.random.Generator, watch_s: float) -> None:
        self.d = d
        self.rng = rng
        self.watch_s = watch_s
        self.client = httpx.AsyncClient(base_url=f"http://127.0.0.1:{d.api.port}", timeout=10)
        self._cmd_id = 0
        # Approvals refused for a stale camera and pressed again (see _approve).
        self.stale_camera_refusals = 0
        # Every missed moment, (moment, why): what the state left for, and who ran late.
        self.misses: list[tuple[str, str]] = []

    @property
    def sim(self) -> SimClient:
        """The simulator's control channel: its truth, its e-stop pin."""
        assert self.d.sim is not None and self.d.sim.client is not None
        return self.d.sim.client

    async def _truth(self) -> list[tuple[str, int]]:
        return [
            (f"{m['channel']}/{m['motor']}", int(m["rack_steps"]))
            for m in (await self.sim.truth())["motors"]
        ]

    async def set_estop(self, pressed: bool) -> None:
        await self.sim.fault("estop_pin", pressed=pressed)

    async def close(self) -> None:
        await self.client.aclose()

    # ----------------------------------------------------------------- interfaces
    async def _send_stop(self, interface: str) -> None:
        """Send a stop; return once it is acknowledged the way that interface says so."""
        d = self.d
        if interface == "rest":
            # Half with a token, half without: STOP needs none.
            headers = {"Authorization": "Bearer planner-dev"} if self.rng.random() < 0.5 else {}
            # A connection of its own, as a panel after a pause has: a pooled one the server
            # is closing for idleness (uvicorn's 5 s keep-alive) fails with no answer.
            headers["Connection"] = "close"
            r = await self.client.post("/api/v1/stop", headers=headers, json={"reason": "bench"})
            if r.status_code != 200 or r.json()["state"] != "ESTOP":
                raise RuntimeError(f"REST STOP answered {r.status_code}: {r.text[:200]}")
        elif interface == "igtl":
            await self._igtl_stop()
        elif interface == "view":
            loop = asyncio.get_running_loop()
            # As viser does: from its own thread, handed to the loop.
            t = threading.Thread(
                target=loop.call_soon_threadsafe, args=(d._view_request, "stop", {})
            )
            t.start()
            await self._until_latched()
            t.join()
        elif interface == "estop_input":
            await self.set_estop(True)
            await self._until_latched()
        elif interface == "task_failure":

            async def crash() -> None:
                raise RuntimeError("bench: a supervised task failed")

            d.supervisor.spawn("bench.crash", crash(), forever=False)
            await self._until_latched()
        elif interface == "none":
            return  # the control: nothing is sent, so the measurement must see motion
        elif interface == "direct":
            stack = d.motion.stack
            assert stack is not None
            await stack.controller.halt()
        else:
            raise ValueError(f"unknown interface {interface!r}")

    async def _until_latched(self) -> None:
        async with asyncio.timeout(2.0):
            while self.d.state not in LATCHED:  # noqa: ASYNC110 - the daemon's own state
                await asyncio.sleep(0.001)
        # Latched is not yet stopped: the acknowledgment is the MCU holding (or the
        # shutdown having ended, for sources that do not wait on the MCU).
        await self.d.service.shutdown.settled()

    async def _igtl_stop(self) -> None:
        assert self.d.igtl is not None
        reader, writer = await asyncio.open_connection("127.0.0.1", self.d.igtl.port)
        try:
            self._cmd_id += 1
            writer.write(codec.encode("STRING", f"CMD_{self._cmd_id}", codec.encode_string("STOP")))
            await writer.drain()
            async with asyncio.timeout(5.0):
                while True:
                    header = codec.decode_header(await reader.readexactly(codec.HEADER_SIZE))
                    body = await reader.readexactly(header.body_size)
                    # The STOP workphase's own STATUS (state-change pushes may come first).
                    if header.type == "STATUS" and header.device == "STOP":
                        status = codec.decode_status(codec.content_of(header, body))
                        if status.code != codec.STATUS_OK:
                            raise RuntimeError(f"OpenIGTLink STOP answered {status}")
                        return
        finally:
            writer.close()

    # ----------------------------------------------------------------- procedure
    async def _start(self, state: State) -> None:
        svc = self.d.service
        if state == State.IDENTIFYING:
            assert svc.identification is not None
            await svc.identification.start("bench")
            return
        if state == State.CALIBRATING:
            async with asyncio.timeout(30.0):
                while True:  # the simulated camera renders its first frames after a moment
                    try:
                        await svc.start_calibration("bench")
                        return
                    except RequestError:
                        await asyncio.sleep(0.1)
        # "least_motion" picks the line nearest where the robot is: the rotation (340 steps
        # over its range) would otherwise dominate every move.
        fallback: tuple[int, tuple[float, float, float]] | None = None
        for _ in range(50):
            target = (
                float(self.rng.uniform(-25, 25)),
                float(self.rng.uniform(-15, 15)),
                float(self.rng.uniform(-45, -25)),
            )
            plan = await svc.submit_target("robot", target, None, "least_motion", "bench")
            if not plan.reachable:
                continue
            now = svc.controller.reported_steps or {}
            longest = max(abs(s - now.get(c, s)) for c, s in plan.step_plan.steps.items())
            if MOVE_STEPS[0] <= longest <= MOVE_STEPS[1]:
                await self._approve(plan.plan_id)
                return
            if longest >= MOVE_STEPS[0] and (fallback is None or longest < fallback[0]):
                fallback = (longest, target)
        if fallback is None:
            raise RuntimeError(f"no reachable target {MOVE_STEPS[0]} steps away in 50 draws")
        # None in range: the shortest move of at least the minimum.
        plan = await svc.submit_target("robot", fallback[1], None, "least_motion", "bench")
        await self._approve(plan.plan_id)

    async def _approve(self, plan_id: str) -> None:
        """Approve as a clinician would: refused while the camera's last frame is too old to
        start a move on (seen 519-527 ms in full suites, between trials), pressed again
        for up to 5 s; any other refusal, or a camera still stale, is the trial's failure.
        The refusal is counted (``stale_camera_refusals``)."""
        svc = self.d.service
        try:
            async with asyncio.timeout(5.0):
                while True:
                    try:
                        await svc.approve(plan_id, "bench")
                        return
                    except RequestError as exc:
                        if "camera" not in str(exc):
                            raise
                        self.stale_camera_refusals += 1
                        await asyncio.sleep(0.1)
        except TimeoutError:
            await svc.approve(plan_id, "bench")  # the refusal itself, with its reason

    async def ready_for(self, state: State) -> None:
        """Bring the daemon to where ``state`` can start: reset, release the e-stop,
        calibrate for positioning."""
        d = self.d
        await self.set_estop(False)
        if d.state in LATCHED:
            await asyncio.sleep(0.05)  # the MCU reports the released pin
            await d.service.reset("bench")
        if state in (State.POSITIONING, State.IDENTIFYING):
            if d.state == State.UNCALIBRATED:
                await simrun.calibrate(d)
            if d.state == State.PLANNED and d.service.plan is not None:
                await d.service.cancel_plan(d.service.plan.plan_id, "bench")
        elif d.state == State.CALIBRATING:
            raise RuntimeError("calibration still running")

    async def trial(self, state: State, moment: str, interface: str) -> Trial:
        d = self.d
        out = Trial(state.value, moment, interface)
        stack = d.motion.stack
        assert stack is not None
        await self.ready_for(state)
        if d.state not in (State.READY, State.UNCALIBRATED, State.POSITIONED):
            raise RuntimeError(f"cannot start a trial in {d.state.value}")
        probe = Moment(d, moment, self.rng)
        stack.controller.phase_listeners.append(probe.on_phase)
        camera = asyncio.get_running_loop().create_task(probe.watch_camera())
        loop = asyncio.get_running_loop()
        try:
            await self._start(state)
            async with asyncio.timeout(30.0):
                while not probe.reached.is_set():
                    if d.state != state:
                        # With the lateness: a freshness fault says who ran late.
                        raise MomentMissed(
                            f"left {state.value} for {d.state.value} before the moment "
                            f"{moment!r}: {d.service.machine.latched_reason or 'no latched cause'}"
                            f" ({await simrun.lateness(d)})"
                        )
                    await asyncio.sleep(0.001)
            t_req = loop.time()
            await self._send_stop(interface)
            t_ack = loop.time()
            held = await self._truth()
            await asyncio.sleep(self.watch_s)
            out.ack_ms = (t_ack - t_req) * 1e3
            # The loop clock is the monotonic clock the simulator stamps its steps with.
            after = await self.sim.request("steps_after", t_s=t_ack)
            last = after["last_step_s"]
            out.stop_ms = 0.0 if last is None else max(0.0, (last - t_req) * 1e3)
            out.steps_after_stop = int(after["count"])
            now = await self._truth()
            out.moved = [
                f"{k}: {a}->{b}" for (k, a), (_, b) in zip(held, now, strict=True) if a != b
            ]
            out.motors_moved_after_stop = bool(out.moved)
            out.latched = d.service.machine.latched_reason
            if d.state not in LATCHED:
                out.failure = f"not latched after the stop: {d.state.value}"
        finally:
            camera.cancel()
            stack.controller.phase_listeners.remove(probe.on_phase)
        return out

    async def recover(self) -> None:
        await _recover(self.d)

    async def trial_retrying(
        self, state: State, moment: str, interface: str, attempts: int = 3
    ) -> tuple[Trial, int]:
        """A trial, run again when its moment was missed; returns it and the misses."""
        for missed in range(attempts):
            try:
                return await self.trial(state, moment, interface), missed
            except MomentMissed as exc:
                last = exc
                self.misses.append((moment, str(exc)))
                await _recover(self.d)
        return Trial(state.value, moment, interface, failure=f"{attempts} misses: {last}"), attempts

    async def baseline(self) -> Trial:
        """The bare STOP: controller.halt() during a positioning move, no interface."""
        stack = self.d.motion.stack
        assert stack is not None
        out = await self.trial(State.POSITIONING, "move", "direct")
        # The procedure never latched: it saw its move end early (READY).
        out.failure = None
        return out


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None, "max": None}
    a = np.asarray(values)
    return {
        "p50": round(float(np.percentile(a, 50)), 3),
        "p99": round(float(np.percentile(a, 99)), 3),
        "max": round(float(a.max()), 3),
    }


def _plan(trials: int) -> list[tuple[State, str, str]]:
    """Every (state, moment, interface), round-robin, until ``trials``; calibration trials
    first, positioning after (one calibration serves them all)."""
    combos = [(s, m, i) for s, moments in MOMENTS.items() for m in moments for i in INTERFACES]
    out = [combos[k % len(combos)] for k in range(trials)]
    return sorted(out, key=lambda c: c[0] != State.CALIBRATING)


async def run(trials: int, seed: int, watch_s: float, baseline_every: int = 10) -> dict[str, Any]:
    results: list[Trial] = []
    baselines: list[Trial] = []
    failures: list[str] = []
    missed = 0
    rng = np.random.default_rng(seed)
    started = time.monotonic()
    with simrun.temp_dir() as tmp:
        d = Daemon(stop_config(seed, Path(tmp)))
        await d.start()
        bench = StopBench(d, rng, watch_s)
        try:
            for k, (state, moment, interface) in enumerate(_plan(trials)):
                try:
                    t, misses = await bench.trial_retrying(state, moment, interface)
                    missed += misses
                except Exception as exc:  # a failed trial is a result with its cause
                    t = Trial(
                        state.value, moment, interface, failure=f"{type(exc).__name__}: {exc}"
                    )
                    await _recover(d)
                results.append(t)
                if t.failure:
                    failures.append(f"{state.value}/{moment}/{interface}: {t.failure}")
                if state == State.POSITIONING and k % baseline_every == 0:
                    try:
                        baselines.append(await bench.baseline())
                    except Exception as exc:
                        failures.append(f"baseline: {type(exc).__name__}: {exc}")
                        await _recover(d)
        finally:
            await bench.close()
            await d.stop()
    done = [t for t in results if t.failure is None]
    return {
        "trials": len(results),
        "completed": len(done),
        "states": sorted({t.state for t in results}),
        "moments": sorted({t.moment for t in results}),
        "interfaces": sorted({t.interface for t in results}),
        "stop_ms": _stats([t.stop_ms for t in done if t.stop_ms is not None]),
        "ack_ms": _stats([t.ack_ms for t in done if t.ack_ms is not None]),
        "steps_after_stop": sum(t.steps_after_stop or 0 for t in done),
        "motors_moved_after_stop": sum(bool(t.motors_moved_after_stop) for t in done),
        "by_interface": {
            i: {
                "trials": sum(t.interface == i for t in done),
                "stop_ms": _stats(
                    [t.stop_ms for t in done if t.interface == i and t.stop_ms is not None]
                ),
                "ack_ms": _stats(
                    [t.ack_ms for t in done if t.interface == i and t.ack_ms is not None]
                ),
            }
            for i in INTERFACES
        },
        "baseline": {
            "name": "controller.halt() called directly during a positioning move",
            "trials": len(baselines),
            "stop_ms": _stats([t.stop_ms for t in baselines if t.stop_ms is not None]),
            "ack_ms": _stats([t.ack_ms for t in baselines if t.ack_ms is not None]),
            "steps_after_stop": sum(t.steps_after_stop or 0 for t in baselines),
        },
        "moments_missed": missed,
        "stale_camera_refusals": bench.stale_camera_refusals,
        "watch_s": watch_s,
        "failures": failures,
        "duration_s": round(time.monotonic() - started, 1),
    }


async def _recover(d: Daemon) -> None:
    """After a failed trial: stop what still moves (the trial's stop may never have
    arrived), release the e-stop, wait for the shutdown, reset."""
    if d.sim is not None and d.sim.client is not None:
        await d.sim.client.fault("estop_pin", pressed=False)
    if d.state in MOVING:
        await d.service.emergency_stop("bench: recovery after a failed trial", "bench")
    await d.service.shutdown.settled()
    await asyncio.sleep(0.1)
    if d.state in LATCHED:
        try:
            await d.service.reset("bench")
        except Exception as exc:
            print(f"reset after a failed trial failed: {exc}", file=sys.stderr)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="needled bench stop", description=__doc__)
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--watch-s", type=float, default=0.6)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    simrun.quiet()
    out = asyncio.run(run(args.trials, args.seed, args.watch_s))
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))
    return 0 if out["completed"] else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
