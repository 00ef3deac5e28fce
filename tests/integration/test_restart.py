"""The daemon as systemd runs it, killed and restarted on the same journal: it never forgets a
needle in the patient, stops the robot on SIGTERM, and loses no acknowledged record."""

from __future__ import annotations

import asyncio
import os
import signal
import sqlite3
from pathlib import Path

import httpx
import pytest

from needled import config
from needled.daemon import Daemon
from needled.procedure.machine import State
from needled.sim.device import SimDevice

from .daemon_proc import (
    CLINICIAN,
    PLANNER,
    DaemonProcess,
    approve,
    calibrate,
    insertion,
    plan,
    start_calibration,
    state,
    wait_state,
    why,
)

pytestmark = [pytest.mark.slow]

TARGET_MM = (5.0, 5.0, -35.0)
# The vertical line to it: 8-9 steps a channel from where calibration leaves the robot (a
# second of motion: POSITIONING is still moving 0.5 s in). For the target alone the planner
# picked lines 4 and 51 steps of Joint_0 away in two runs (the whole-step candidates' tip
# errors decide), and 51 steps are 6 s of a walk that positions three times.
ENTRY_MM = (5.0, 5.0, 0.0)


async def _drive(c: httpx.AsyncClient, to: str) -> None:
    """From UNCALIBRATED (or RETRACTED) to the state ``to``, as the panel would."""
    if await state(c) == "RETRACTED" and to != "RETRACTED":
        await insertion(c, "retracted")
    if to in ("UNCALIBRATED", "RETRACTED"):
        return
    if to == "CALIBRATING":
        await start_calibration(c)
        await asyncio.sleep(1.0)
        return
    await calibrate(c)
    if to == "READY":
        return
    p = await plan(c, TARGET_MM, ENTRY_MM)
    if to == "PLANNED":
        return
    await approve(c, p["plan_id"])
    if to == "POSITIONING":
        await asyncio.sleep(0.5)
        return
    assert await wait_state(c, "POSITIONING") == "POSITIONED", await why(c)
    if to == "POSITIONED":
        return
    await insertion(c, "start")
    if to == "INSERTING":
        return
    await insertion(c, "complete")
    assert to == "INSERTED", to


# (state to kill in, latch it with a STOP first, the state the restart must come back in)
WALK = [
    ("UNCALIBRATED", False, "UNCALIBRATED"),
    ("CALIBRATING", False, "UNCALIBRATED"),
    ("READY", False, "UNCALIBRATED"),
    ("PLANNED", False, "UNCALIBRATED"),
    ("POSITIONING", False, "UNCALIBRATED"),
    ("POSITIONED", False, "UNCALIBRATED"),
    ("INSERTING", False, "RETRACTED"),
    ("RETRACTED", False, "RETRACTED"),  # the restarted daemon killed again, needle still in
    ("RETRACTED", True, "RETRACTED"),  # ESTOP with the needle (possibly) in
    ("UNCALIBRATED", True, "UNCALIBRATED"),  # ESTOP with no needle in
    ("INSERTED", False, "RETRACTED"),
]


@pytest.mark.asyncio
@pytest.mark.timeout(600)
async def test_kill_9_in_every_state_comes_back_where_it_is_safe(tmp_path: Path) -> None:
    seen: list[tuple[str, str, str]] = []
    proc = DaemonProcess(tmp_path)
    try:
        await proc.start()
        for kill_in, latched, expect in WALK:
            async with proc.client() as c:
                await _drive(c, kill_in)
                assert await state(c) == kill_in, await why(c)
                if latched:
                    r = await c.post("/api/v1/stop")
                    assert r.json()["state"] == "ESTOP"
                before = (await c.get("/api/v1/sim/truth", headers=PLANNER)).json()
            sim_pid = proc.sim_pid()
            proc.kill()
            await proc.start()
            async with proc.client() as c:
                # The simulated robot outlived the daemon, as hardware does, and is found
                # where it was: same process, same true motor positions.
                assert proc.sim_pid() == sim_pid is not None
                after = (await c.get("/api/v1/sim/truth", headers=PLANNER)).json()
                # Killed mid-move, the MCU finishes steps until its watchdog stops every
                # channel (500 ms at 8 steps/s: 4, one more for a phase under way).
                bound = 5 if kill_in in ("CALIBRATING", "POSITIONING") and not latched else 0
                moved = [
                    abs(a["rack_steps"] - b["rack_steps"])
                    for a, b in zip(after["motors"], before["motors"], strict=True)
                ]
                assert max(moved) <= bound, (kill_in, moved)
                assert after["needle_tip_mm"] == before["needle_tip_mm"]
                now = await state(c)
                status = (await c.get("/api/v1/status")).json()
                seen.append((kill_in if not latched else f"ESTOP after {kill_in}", now, expect))
                assert now == expect, (seen, proc.log_tail())
                if expect == "RETRACTED":
                    # Still, and says why: nothing may move until the needle is out.
                    assert status["recovery"] is not None
                    assert "needle may be in the patient" in status["recovery"]
                    assert "unclean stop" in status["recovery"]
                    r = await c.post("/api/v1/calibration", headers=CLINICIAN)
                    assert r.status_code == 409
                    proc_view = (await c.get("/api/v1/procedure", headers=PLANNER)).json()
                    assert proc_view["recovery"] == status["recovery"]
        # A clean stop with the needle in comes back RETRACTED too, and says it was clean.
        # The daemon switched its simulator off; the next one powers up where it stopped.
        async with proc.client() as c:
            before = (await c.get("/api/v1/sim/truth", headers=PLANNER)).json()
        assert proc.terminate() == 0
        assert proc.sim_pid() is None
        await proc.start()
        async with proc.client() as c:
            after = (await c.get("/api/v1/sim/truth", headers=PLANNER)).json()
            # Powered up again, the valves start in phase 0 and each motor follows it: a rack
            # one phase off moves that one step (real pneumatic motors do; only a firmware
            # that restored the valves' last phase would spare it). None moves further.
            moved = [
                a["rack_steps"] - b["rack_steps"]
                for a, b in zip(after["motors"], before["motors"], strict=True)
            ]
            assert all(abs(m) <= 1 for m in moved), moved
            assert after["needle_tip_mm"] == before["needle_tip_mm"]
            assert await state(c) == "RETRACTED"
            assert "after a clean stop" in (await c.get("/api/v1/status")).json()["recovery"]
    finally:
        proc.ensure_dead()
    db = sqlite3.connect(tmp_path / "journal.sqlite3")
    kinds = [k for (k,) in db.execute("SELECT kind FROM records ORDER BY id")]
    # Every kill -9 is on record as an unclean stop; the SIGTERM was not one.
    assert kinds.count("daemon.unclean_stop") == len(WALK)
    assert kinds.count("daemon.stop") == 1


def _recovering_config(full_config: config.Config, journal: Path) -> config.Config:
    return full_config.model_copy(update={"journal": config.JournalConfig(path=journal)})


@pytest.mark.asyncio
@pytest.mark.timeout(120)
async def test_sigterm_mid_move_stops_the_true_motors_within_100_ms(
    full_config: config.Config,
) -> None:
    d = Daemon(full_config)
    loop = asyncio.get_running_loop()
    runner = loop.create_task(d.run_until_stopped())
    try:
        async with asyncio.timeout(30):
            while d.lifecycle != "RUNNING":  # noqa: ASYNC110 - the daemon's own lifecycle
                await asyncio.sleep(0.05)
        from needled.bench import simrun

        await simrun.calibrate(d)
        far = await d.service.submit_target("robot", (25.0, -10.0, -40.0), None, None, "t")
        await d.service.approve(far.plan_id, "test")
        stack = d.motion.stack
        assert stack is not None and d.sim is not None and d.sim.client is not None
        # Keep the simulated robot on after the daemon lets go, to look at its MCU then.
        d.sim.started_here = False
        async with asyncio.timeout(10):
            while stack.controller.phase != "moving":  # noqa: ASYNC110
                await asyncio.sleep(0.005)
        await asyncio.sleep(0.3)
        steps_before = (await d.sim.client.truth())["steps_total"]
        t_signal = loop.time()
        os.kill(os.getpid(), signal.SIGTERM)
        await asyncio.wait_for(runner, 30)
    finally:
        if not runner.done():
            d.request_stop()
            await runner
    assert steps_before > 0
    # The last true step came at most 100 ms after the signal, and the MCU was left with
    # no channel moving when the daemon let go of the port.
    again = SimDevice(full_config, None)
    await again.start()
    try:
        assert again.client is not None
        truth = await again.client.truth()
    finally:
        again.started_here = True
        await again.stop()
    assert truth["last_step_s"] - t_signal <= 0.100
    assert truth["moving_mask"] == 0
    records = [r async for r in _records(full_config.journal.path)]
    halted = [r for r in records if r[0] == "daemon.halted"]
    assert halted and '"mcu_still":true' in halted[-1][1]


async def _records(path: Path):  # type: ignore[no-untyped-def]
    db = sqlite3.connect(path)
    try:
        for kind, payload in db.execute("SELECT kind, payload FROM records ORDER BY id"):
            yield kind, payload
    finally:
        db.close()


@pytest.mark.asyncio
@pytest.mark.timeout(180)
async def test_sigkill_under_a_burst_loses_no_acknowledged_record(tmp_path: Path) -> None:
    """40 concurrent registrations, SIGKILL while the last of 200 are in flight: every one
    answered 200 is in the journal."""
    proc = DaemonProcess(tmp_path)
    acknowledged: list[int] = []
    try:
        await proc.start()
        limits = httpx.Limits(max_connections=40)
        async with httpx.AsyncClient(base_url=proc.base_url, timeout=20, limits=limits) as c:
            sem = asyncio.Semaphore(40)
            killed = asyncio.Event()

            async def register(k: int) -> None:
                # Each registration a distinct translation of k mm along x: it names itself.
                fiducials = [
                    {"robot_mm": [p[0] + k, p[1], p[2]], "scanner_mm": list(p)}
                    for p in ((0, 0, 0), (50, 0, 0), (0, 50, 0), (0, 0, 50))
                ]
                async with sem:
                    if k == 190:
                        loop = asyncio.get_running_loop()
                        loop.call_later(0.05, lambda: (proc.kill(), killed.set()))
                    try:
                        r = await c.post(
                            "/api/v1/registration",
                            headers=PLANNER,
                            json={"frame": "scanner_ras", "fiducials": fiducials},
                        )
                    except httpx.TransportError:
                        return
                    if r.status_code == 200:
                        acknowledged.append(k)

            await asyncio.gather(*(register(k) for k in range(200)))
            assert killed.is_set()
    finally:
        proc.ensure_dead()
    assert 100 <= len(acknowledged) < 200, len(acknowledged)
    db = sqlite3.connect(tmp_path / "journal.sqlite3")
    import json

    journaled = {
        round(json.loads(p)["T_robot_scanner_ras"][0][3])
        for (p,) in db.execute("SELECT payload FROM records WHERE kind = 'registration.loaded'")
    }
    lost = sorted(set(acknowledged) - journaled)
    assert lost == [], f"{len(lost)} acknowledged registrations not in the journal: {lost}"


@pytest.mark.asyncio
async def test_a_journal_ending_mid_procedure_restarts_safe_in_process(
    full_config: config.Config, tmp_path: Path
) -> None:
    """The same rule in-process, for the states the kill walk cannot reach cheaply: a FAULT
    with the needle in comes back RETRACTED, a FAULT without it UNCALIBRATED."""
    from needled.journal import JournalStore

    for to, needle_in, expect in (
        ("FAULT", True, State.RETRACTED),
        ("FAULT", False, State.UNCALIBRATED),
    ):
        path = tmp_path / f"{to}-{needle_in}.sqlite3"
        store = JournalStore(path)
        store.open()
        store.append("daemon.start", {})
        store.append(
            "procedure.transition",
            {
                "from": "INSERTED" if needle_in else "READY",
                "to": to,
                "trigger": "fault",
                "cause": "t",
                "actor": "t",
                "needle_in": needle_in,
            },
        )
        store.close()
        cfg = _recovering_config(full_config, path)
        cfg = cfg.model_copy(update={"vision": cfg.vision.model_copy(update={"enabled": False})})
        d = Daemon(cfg)
        await d.start()
        try:
            assert d.state == expect
            assert d.service.machine.recovery is not None
            assert d.service.machine.recovery["previous_state"] == "FAULT"
            assert d.service.machine.recovery["clean_stop"] is False
        finally:
            await d.stop()


@pytest.mark.asyncio
@pytest.mark.timeout(120)
async def test_a_daemon_finds_a_simulator_started_by_hand_and_leaves_it_on(
    test_config: config.Config, tmp_path: Path
) -> None:
    """``needled sim`` first, as a researcher would run it: the daemon attaches to it (it is
    the robot), and a clean daemon stop leaves it on, as it leaves hardware on."""
    import json as _json
    import sys

    spec = tmp_path / "spec.json"
    spec.write_text(_json.dumps({"config": test_config.model_dump(mode="json"), "base_dir": None}))
    sim = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "needled",
        "sim",
        "--spec",
        str(spec),
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.DEVNULL,
    )
    try:
        device = SimDevice(test_config, None)
        async with asyncio.timeout(60):
            while device.paths.read_endpoint() is None:  # noqa: ASYNC110 - another process
                await asyncio.sleep(0.1)
        d = Daemon(test_config)
        await d.start()
        try:
            assert d.sim is not None and d.sim.pid == sim.pid and not d.sim.started_here
            assert d.component_health()["sim"]["ok"]
        finally:
            await d.stop()
        assert sim.returncode is None  # still on
        assert device.paths.read_endpoint() is not None
    finally:
        sim.terminate()
        assert await asyncio.wait_for(sim.wait(), 10) == 0
    assert device.paths.read_endpoint() is None  # it says it is gone
