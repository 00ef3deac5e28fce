"""The whole procedure over HTTP against the simulated robot, MCU and camera."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

import httpx
import numpy as np
import pytest
import pytest_asyncio

from needled import config
from needled.bench import simrun
from needled.daemon import Daemon
from needled.events import Subscription
from needled.procedure.progress import Progress

CLINICIAN = {"Authorization": "Bearer clinician-dev"}
PLANNER = {"Authorization": "Bearer planner-dev"}
SERVICE = {"Authorization": "Bearer service-dev"}

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]


@pytest_asyncio.fixture
async def sim(exact_config: config.Config) -> AsyncIterator[tuple[Daemon, httpx.AsyncClient]]:
    # A robot built exactly to its URDF: the flow's checks are of the procedure's own
    # resolution (0.2 mm); the as-built robot's are the benches' (nominal and ours rows).
    d = Daemon(exact_config)
    await d.start()
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{d.api.port}", timeout=10) as c:
        yield d, c
    await d.stop()


async def _wait_state(c: httpx.AsyncClient, leave: str, timeout_s: float = 60.0) -> str:
    async with asyncio.timeout(timeout_s):
        while True:
            state = (await c.get("/api/v1/procedure", headers=PLANNER)).json()["state"]
            if state != leave:
                return str(state)
            await asyncio.sleep(0.2)


async def _calibrate(d: Daemon, c: httpx.AsyncClient) -> dict[str, Any]:
    async with asyncio.timeout(20):
        while True:  # the simulated camera needs a moment to render its first frames
            r = await c.post("/api/v1/calibration", headers=CLINICIAN)
            if r.status_code == 202:
                break
            if r.status_code == 409 and r.json()["state"] != "UNCALIBRATED":
                # Latched while the camera started: say why, not only that it is latched.
                raise AssertionError(await simrun.why(d))
            assert r.status_code == 409 and "camera" in r.json()["detail"], r.json()
            await asyncio.sleep(0.3)
    state = await _wait_state(c, "CALIBRATING")
    assert state == "READY", await simrun.why(d)
    return dict((await c.get("/api/v1/calibration", headers=PLANNER)).json())


async def _plan(c: httpx.AsyncClient, target_mm: list[float]) -> dict[str, Any]:
    r = await c.post(
        "/api/v1/targets", headers=PLANNER, json={"frame": "robot", "target_mm": target_mm}
    )
    plan = dict(r.json())
    assert r.status_code == 200 and plan["reachable"], plan
    return plan


async def _approve(c: httpx.AsyncClient, plan: dict[str, Any]) -> None:
    r = await c.post(f"/api/v1/plans/{plan['plan_id']}/approve", headers=CLINICIAN)
    assert r.status_code == 202, r.text


@pytest.mark.asyncio
async def test_calibrate_plan_approve_position_insert_retract(
    sim: tuple[Daemon, httpx.AsyncClient],
) -> None:
    d, c = sim
    # Nothing moves before calibration: a plan is refused with the state named.
    r = await c.post(
        "/api/v1/targets", headers=PLANNER, json={"frame": "robot", "target_mm": [0, 0, -30]}
    )
    assert r.status_code == 409 and r.json()["state"] == "UNCALIBRATED"

    progress = d.bus.subscribe("procedure.progress", maxsize=1000)
    cal = await _calibrate(d, c)
    said = _drain(progress)
    # The clinician is told each stage in words, and each move's duration while it runs.
    assert said[0].stage == "zeroing Joint_0, Joint_1_1, Joint_3_1, Joint_1_2 (group 1 of 1)"
    assert {p.activity for p in said} == {"CALIBRATING"}
    assert [p for p in said if p.move_s > 0], said
    assert (await c.get("/api/v1/procedure", headers=PLANNER)).json()["progress"] is None
    assert [j["joint"] for j in cal["result"]["joints"]] == [
        "Joint_0",
        "Joint_1_1",
        "Joint_3_1",
        "Joint_1_2",
    ]
    # Against the simulator's truth: the host's joint values now match the true joints.
    truth = (await c.get("/api/v1/sim/truth", headers=PLANNER)).json()["joints"]
    host = d.service.controller.reported_joints()
    assert host is not None
    assert abs(host["Joint_1_1"] * 1e3 - truth["Joint_1_1_mm"]) < 0.2
    assert abs(host["Joint_3_1"] * 1e3 - truth["Joint_3_1_mm"]) < 0.2
    assert abs(host["Joint_1_2"] * 1e3 - truth["Joint_1_2_mm"]) < 0.2
    assert abs(host["Joint_0"] - truth["Joint_0_rad"]) < 0.0035  # 0.2 degrees
    # A frame exposed before calibration declared the counts is in the power-up count frame:
    # the following-error check must not compare it (it once tripped the first move).
    svc = d.service
    latest = svc.watch.latest_seen  # what the camera's measurements on the bus last said
    assert latest is not None
    try:
        before = svc.controller.declared_at_s - 0.01
        svc.watch.latest_seen = (before, {"Joint_0": 0.5})
        assert svc.watch.following_error_steps() is None
        svc.watch.latest_seen = (before + 0.02, {"Joint_0": 0.5})
        assert (svc.watch.following_error_steps() or 0.0) > 50.0  # 0.5 rad from the counts
    finally:
        svc.watch.latest_seen = latest

    # A scanner-frame plan carries what a planning client needs to check it alone: its
    # request as sent, the registration used, and the calibration's fractional zeros.
    a = np.radians(20.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    shift = np.array([40.0, -25.0, 300.0])  # robot = rot @ scanner + shift
    robot_pts = np.array([[0, 0, 0], [60, 0, 0], [0, 60, 0], [0, 0, -60], [30, 30, 10.0]])
    fiducials = [{"robot_mm": list(p), "scanner_mm": list(rot.T @ (p - shift))} for p in robot_pts]
    r = await c.post(
        "/api/v1/registration",
        headers=PLANNER,
        json={"frame": "scanner_ras", "fiducials": fiducials},
    )
    assert r.status_code == 200, r.text
    target_scanner = rot.T @ (np.array([12.0, -6.0, -40.0]) - shift)
    r = await c.post(
        "/api/v1/targets",
        headers=PLANNER,
        json={"frame": "scanner_ras", "target_mm": list(target_scanner)},
    )
    scanner_plan = r.json()
    assert r.status_code == 200 and scanner_plan["reachable"], scanner_plan
    assert scanner_plan["frame"] == "scanner_ras"
    assert np.allclose(scanner_plan["target_mm"], target_scanner, atol=1e-9)
    T = np.array(scanner_plan["registration"]["T_robot_scanner_ras"])
    recomputed = T @ np.array([*scanner_plan["target_mm"], 1.0])
    assert np.allclose(recomputed[:3], scanner_plan["target_robot_mm"], atol=1e-6)
    assert np.allclose(recomputed[:3], [12.0, -6.0, -40.0], atol=1e-6)
    zeros = {int(ch): z for ch, z in scanner_plan["zero_offsets_steps"].items()}
    assert zeros == {
        ch: spec.zero_offset_steps
        for ch, spec in d.kinematics.steps.channels.items()  # type: ignore[union-attr]
    }
    assert any(z != round(z) for z in zeros.values())  # calibrated: fractional
    r = await c.post(f"/api/v1/plans/{scanner_plan['plan_id']}/cancel", headers=PLANNER)
    assert r.status_code == 200, r.text

    plan = await _plan(c, [12, -6, -40])
    assert plan["reachable"] and plan["predicted_tip_error_mm"] < 0.1
    assert plan["registration"] is None and plan["target_mm"] == [12, -6, -40]
    # The planner may plan but never approve; approval names the exact plan.
    r = await c.post(f"/api/v1/plans/{plan['plan_id']}/approve", headers=PLANNER)
    assert r.status_code == 403
    r = await c.post("/api/v1/plans/0123456789ab/approve", headers=CLINICIAN)
    assert r.status_code == 409 and "not the current plan" in r.json()["detail"]
    from_steps = dict(d.service.controller.reported_steps or {})
    assert d.service.plan is not None
    to_steps = d.service.plan.step_plan.steps
    r = await c.post(f"/api/v1/plans/{plan['plan_id']}/approve", headers=CLINICIAN)
    assert r.status_code == 202
    following: list[float] = []
    shown: list[dict[str, Any]] = []
    while d.state == "POSITIONING":  # the safety monitor's view while the robot moves
        gap = d.service.watch.following_error_steps()
        if gap is not None:
            following.append(gap)
        view = (await c.get("/api/v1/procedure", headers=PLANNER)).json()
        if view["state"] == "POSITIONING" and view["progress"] is not None:
            shown.append(view["progress"])
        await asyncio.sleep(0.05)
    assert d.state == "POSITIONED", await simrun.why(d)
    said = _drain(progress)
    assert said[0].stage == "moving to the plan" and said[0].move_s == 0.0
    # The move's duration as told is the MCU's: its longest channel at the move's rate.
    longest = max(abs(to_steps[ch] - from_steps[ch]) for ch in to_steps)
    rate_hz = min(d.cfg.procedure.move_rate_hz, d.cfg.motion.max_step_rate_hz)
    assert said[1].move_s == pytest.approx(longest / rate_hz)
    assert said[-1].stage == "checking the position with the camera"
    assert shown and {v["activity"] for v in shown} == {"POSITIONING"}
    assert (await c.get("/api/v1/procedure", headers=PLANNER)).json()["progress"] is None
    # The safety monitor judged the move from the camera throughout, within its limit.
    assert "following_error" in [m.name for m in d.service.safety.monitors]
    assert len(following) > 10 and all(0.0 <= g < 4.0 for g in following)

    guidance = (await c.get("/api/v1/insertion", headers=PLANNER)).json()["guidance"]
    assert guidance["insertion_depth_mm"] == pytest.approx(plan["insertion_depth_mm"], abs=0.01)
    # The tip error predicted from the line the camera measured after the move (mm).
    positioned = (await c.get("/api/v1/journal?kind=positioning.result", headers=PLANNER)).json()
    predicted = positioned["records"][0]["payload"]["predicted_tip_error_mm"]
    assert guidance["predicted_tip_error_mm"] == pytest.approx(predicted, abs=1e-3)
    assert 0.0 <= predicted < 0.6
    for action, state in (("start", "INSERTING"), ("complete", "INSERTED")):
        r = await c.post(f"/api/v1/insertion/{action}", headers=CLINICIAN)
        assert r.status_code == 200 and r.json()["state"] == state
    # With the needle in, nothing may move the robot.
    r = await c.post("/api/v1/calibration", headers=CLINICIAN)
    assert r.status_code == 409 and r.json()["state"] == "INSERTED"
    tip = (await c.get("/api/v1/sim/truth", headers=PLANNER)).json()["needle_tip_mm"]
    error_mm = sum((a - b) ** 2 for a, b in zip(tip, [12, -6, -40], strict=True)) ** 0.5
    assert error_mm < 1.0  # needle play and hand depth error included
    final = (await c.get("/api/v1/journal?kind=needle.final", headers=PLANNER)).json()
    assert final["records"][0]["payload"]["sim_true_error_mm"] == pytest.approx(error_mm)
    for action, state in (("retract", "RETRACTED"), ("retracted", "READY")):
        r = await c.post(f"/api/v1/insertion/{action}", headers=CLINICIAN)
        assert r.status_code == 200 and r.json()["state"] == state


def _drain(sub: Subscription) -> list[Progress]:
    out = []
    while (event := sub.get_nowait()) is not None:
        out.append(event.payload)
    return out


async def _true_joints(c: httpx.AsyncClient) -> dict[str, float]:
    """The simulator's truth, as a test client reads it: through /api/v1/sim/truth."""
    r = await c.get("/api/v1/sim/truth", headers=PLANNER)
    assert r.status_code == 200
    return dict(r.json()["joints"])


@pytest.mark.asyncio
async def test_stop_mid_move_holds_and_latches(sim: tuple[Daemon, httpx.AsyncClient]) -> None:
    d, c = sim
    await _calibrate(d, c)
    plan = await _plan(c, [-20, 15, -35])
    await _approve(c, plan)
    await asyncio.sleep(1.0)  # mid-move
    r = await c.post("/api/v1/stop", headers=PLANNER, json={"reason": "test STOP"})
    assert r.status_code == 200 and r.json()["state"] == "ESTOP"
    await asyncio.sleep(0.3)
    held = await _true_joints(c)
    await asyncio.sleep(1.0)
    assert await _true_joints(c) == held  # holding, not creeping on
    assert d.state == "ESTOP"
    r = await c.post("/api/v1/reset", headers=CLINICIAN)
    assert r.json()["state"] == "READY"  # zero still known after a STOP


@pytest.mark.asyncio
async def test_mcu_reset_mid_move_faults_and_requires_recalibration(
    sim: tuple[Daemon, httpx.AsyncClient],
) -> None:
    d, c = sim
    await _calibrate(d, c)
    plan = await _plan(c, [20, 10, -45])
    await _approve(c, plan)
    await asyncio.sleep(0.8)
    r = await c.post("/api/v1/sim/faults", headers=PLANNER, json={"kind": "mcu_reset"})
    assert r.status_code == 403  # fault injection is a service-role tool
    r = await c.post("/api/v1/sim/faults", headers=SERVICE, json={"kind": "mcu_reset"})
    assert r.status_code == 200
    assert await _wait_state(c, "POSITIONING", 10) == "FAULT"
    status = (await c.get("/api/v1/status")).json()
    assert status["position_known"] is False and "MCU reset" in status["fault_reason"]
    r = await c.post("/api/v1/reset", headers=CLINICIAN)
    assert r.json()["state"] == "UNCALIBRATED"
    r = await c.post(
        "/api/v1/targets", headers=PLANNER, json={"frame": "robot", "target_mm": [0, 0, -30]}
    )
    assert r.status_code == 409


@pytest.mark.asyncio
async def test_link_loss_mid_move_faults_and_requires_recalibration(
    sim: tuple[Daemon, httpx.AsyncClient],
) -> None:
    d, c = sim
    await _calibrate(d, c)
    plan = await _plan(c, [-15, -10, -40])
    await _approve(c, plan)
    await asyncio.sleep(0.8)
    r = await c.post(
        "/api/v1/sim/faults", headers=SERVICE, json={"kind": "link_bytes", "drop_probability": 1.0}
    )
    assert r.status_code == 200
    assert await _wait_state(c, "POSITIONING", 10) == "FAULT"
    assert d.service.machine.position_known is False
    r = await c.post(
        "/api/v1/sim/faults", headers=SERVICE, json={"kind": "link_bytes", "drop_probability": 0.0}
    )
    stack = d.motion.stack
    assert stack is not None
    await asyncio.wait_for(stack.link.connected.wait(), 10)
    # Back within the MCU's 500 ms watchdog or not: the robot is still, not finishing the
    # move nobody supervised.
    await asyncio.sleep(0.5)
    held = await _true_joints(c)
    await asyncio.sleep(0.6)
    assert await _true_joints(c) == held
    r = await c.post("/api/v1/reset", headers=CLINICIAN)
    assert r.status_code == 200 and r.json()["state"] == "UNCALIBRATED"


@pytest.mark.asyncio
async def test_stalled_motor_mid_move_trips_following_error_and_loses_the_zero(
    sim: tuple[Daemon, httpx.AsyncClient],
) -> None:
    d, c = sim
    await _calibrate(d, c)
    plan = await _plan(c, [25, 20, -45])
    counts = d.service.controller.reported_steps or {}
    travel = {int(ch): abs(s - counts[int(ch)]) for ch, s in plan["steps"].items()}
    channel = max(travel, key=lambda ch: travel[ch])
    assert travel[channel] >= 15  # long enough to stall half way
    await _approve(c, plan)
    await asyncio.sleep(0.4)
    fault = {"kind": "motor_stall", "channel": channel, "stalled": True}
    r = await c.post("/api/v1/sim/faults", headers=SERVICE, json=fault)
    assert r.status_code == 200
    # The MCU keeps counting steps the motor does not make; the camera sees it stand still.
    assert await _wait_state(c, "POSITIONING", 10) == "FAULT"
    status = (await c.get("/api/v1/status")).json()
    assert "following error" in status["fault_reason"]
    # ... and names the motor that fell behind, with both sides' counts.
    assert f"channel {channel} (" in status["fault_reason"], status["fault_reason"]
    assert "camera " in status["fault_reason"] and "MCU " in status["fault_reason"]
    await c.post("/api/v1/sim/faults", headers=SERVICE, json={**fault, "stalled": False})
    r = await c.post("/api/v1/reset", headers=CLINICIAN)
    assert r.json()["state"] == "UNCALIBRATED"  # the counts no longer say where it is


@pytest.mark.asyncio
async def test_hardware_estop_while_idle_latches_and_blocks_reset_until_released(
    sim: tuple[Daemon, httpx.AsyncClient],
) -> None:
    d, c = sim
    await _calibrate(d, c)
    r = await c.post(
        "/api/v1/sim/faults", headers=SERVICE, json={"kind": "estop_pin", "pressed": True}
    )
    assert r.status_code == 200
    assert await _wait_state(c, "READY", 5) == "ESTOP"
    proc = (await c.get("/api/v1/procedure", headers=PLANNER)).json()
    assert proc["latched_reason"] == "estop_input: e-stop button pressed (MCU input)"
    # What a failed wait would say: the latch's cause and how late each side ran.
    why = await simrun.why(d)
    assert why.startswith(f"ESTOP: {proc['latched_reason']} (daemon loop lag max "), why
    assert "simulated MCU clock gap max" in why and "camera frame gap max" in why, why
    assert "daemon vision: measurements up to" in why, why
    r = await c.post("/api/v1/reset", headers=CLINICIAN)
    assert r.status_code == 409 and "ESTOP_ACTIVE" in r.json()["detail"]
    assert d.state == "ESTOP"  # still latched: the button is still pressed
    await c.post(
        "/api/v1/sim/faults", headers=SERVICE, json={"kind": "estop_pin", "pressed": False}
    )
    r = await c.post("/api/v1/reset", headers=CLINICIAN)
    assert r.status_code == 200 and r.json()["state"] == "READY"
