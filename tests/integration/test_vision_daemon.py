"""The daemon with its simulated camera: frames flow, joints are measured against truth."""

from __future__ import annotations

import asyncio
import os
import threading
from pathlib import Path

import httpx
import pytest

from needled import config
from needled.daemon import Daemon
from needled.vision.pipeline import VISION_JOINTS

PLANNER = {"Authorization": "Bearer planner-dev"}


@pytest.mark.asyncio
async def test_camera_measures_the_true_joints_and_serves_jpeg(
    exact_config: config.Config,
) -> None:
    # Built exactly to its URDF, so the camera's reading must match the truth to 0.5 mm.
    d = Daemon(exact_config)
    sub = d.bus.subscribe(VISION_JOINTS.name)
    await d.start()
    try:
        assert d.vision is not None and d.sim is not None and d.sim.client is not None
        readings = []
        for _ in range(40):
            event = await asyncio.wait_for(sub.get(), 10.0)
            readings.append(event.payload)
        true = await d.sim.client.joints()  # nothing moves: truth is constant
        last = readings[-1]
        for joint in ("Joint_1_1", "Joint_1_2", "Joint_3_1"):
            r = last.reading(joint)
            assert r is not None, joint
            assert r.valid and abs(r.q - true[joint]) < 0.5e-3, (joint, r.q, true[joint])
        r0 = last.reading("Joint_0")
        assert r0 is not None and r0.valid and abs(r0.q - true["Joint_0"]) < 0.005
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{d.api.port}") as c:
            for _ in range(50):
                r = await c.get("/api/v1/camera/frame.jpg", headers=PLANNER)
                if r.status_code == 200:
                    break
                await asyncio.sleep(0.1)
            assert r.status_code == 200 and r.content[:2] == b"\xff\xd8"
            assert (await c.get("/api/v1/camera/frame.jpg")).status_code == 401
            vision = (await c.get("/api/v1/status")).json()["components"]["vision"]
            assert vision["ok"] and vision["fps_hz"] > 5
            # The simulator says how late it ran its devices: frames came one period apart
            # at least (a gap of 0 would be a measure that never ran).
            late = (await c.get("/api/v1/sim/truth", headers=PLANNER)).json()["lateness"]
            period_ms = 1000.0 / exact_config.sim.camera.fps_hz
            assert late["camera_frame_gap_max_ms"] >= 0.9 * period_ms, late
            assert late["mcu_clock_gap_max_ms"] > 0.0 and late["mcu_clock_stalls"] >= 0, late
        # ... and the daemon's vision thread how late it was with them.
        pipeline = d.vision.pipeline
        assert pipeline is not None
        assert pipeline.delivery_gap_max_ms >= 0.9 * period_ms
        assert 0.0 < pipeline.processing_max_ms <= pipeline.latency_max_ms
    finally:
        await d.stop()


@pytest.mark.asyncio
async def test_camera_routes_say_when_vision_is_off(test_config: config.Config) -> None:
    d = Daemon(test_config)
    await d.start()
    try:
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{d.api.port}") as c:
            r = await c.get("/api/v1/camera/frame.jpg", headers=PLANNER)
            assert r.status_code == 409 and "disabled" in r.json()["detail"]
    finally:
        await d.stop()


def _children(pid: int) -> list[str]:
    return Path(f"/proc/{pid}/task/{pid}/children").read_text().split()


@pytest.mark.asyncio
async def test_the_control_threads_run_real_time_and_nothing_else_inherits_it(
    full_config: config.Config,
) -> None:
    # Round robin for the loop, vision, kinematics and the journal's writer; the simulator
    # raises only its MCU clock, and its camera process stays at normal priority.
    d = Daemon(full_config)
    await d.start()
    try:
        if os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK != os.SCHED_RR:
            pytest.skip("SCHED_RR not permitted here")
        assert d.vision is not None and d.vision.pipeline is not None and d.sim is not None
        vision = d.vision.pipeline._thread
        assert vision is not None and vision.native_id is not None
        journal = list(d.journal._executor._threads) if d.journal._executor else []
        # The reader too: at normal priority it held the GIL while preempted (see journal.py).
        journal += list(d.journal._read_executor._threads) if d.journal._read_executor else []
        kinematics = list(d.kinematics._pool._threads) if d.kinematics._pool else []
        assert len(journal) == 2 and kinematics
        control = {"loop": threading.get_native_id(), "vision": vision.native_id}
        control |= {f"journal {t.name}": t.native_id for t in journal}
        control |= {f"kinematics {t.name}": t.native_id for t in kinematics}
        rt = full_config.daemon.realtime_priority
        for name, tid in control.items():
            assert tid is not None
            policy = os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK
            assert (policy, os.sched_getparam(tid).sched_priority) == (os.SCHED_RR, rt), name
        endpoint = d.sim.paths.read_endpoint()
        assert endpoint is not None
        sim_pid = int(endpoint["pid"])
        assert os.sched_getscheduler(sim_pid) & ~os.SCHED_RESET_ON_FORK == os.SCHED_RR
        children = _children(sim_pid)
        assert children, "the simulated camera runs in a process of its own"
        for pid in map(int, children):
            assert os.sched_getscheduler(pid) == os.SCHED_OTHER, pid
    finally:
        await d.stop()
