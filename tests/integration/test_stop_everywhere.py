"""STOP and faults in every state that moves, at every moment, from every interface,
judged by the simulator's true motors (the safety issue's scenario walk).

One simulated daemon per state (the shipped config, every simulator error on, OpenIGTLink
on). For each moment inside the state and each interface, the trial of ``needled bench
stop`` runs: start the motion, wait for the moment, stop, then watch the true motors.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import pytest
import pytest_asyncio

from needled.bench import simrun
from needled.bench.stop import INTERFACES, MOMENTS, StopBench, Trial, stop_config
from needled.daemon import Daemon
from needled.procedure.machine import LATCHED, TABLE, State

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

# Long enough for a task left running to reach its next move (a calibration's camera
# reading takes ~0.5 s, a step at 8 Hz 125 ms).
WATCH_S = 0.6
ALL_JOINTS = ["Joint_0", "Joint_1_1", "Joint_3_1", "Joint_1_2"]


@pytest_asyncio.fixture
async def bench(tmp_path: Path, request: pytest.FixtureRequest) -> AsyncIterator[StopBench]:
    cfg = stop_config(11, tmp_path)
    # The calibration walk runs the shipped calibration, whose first move squares the
    # coupled pairs in their end stops: its STOPs land in that move. The other walks only
    # need a calibrated robot; without squaring each of their calibrations is 10-20 s less.
    squaring = request.node.name.startswith("test_stop_during_calibration")
    # This walk tests STOP, on a robot that is not identified: its URDF-as-given model
    # reads the as-built middle joint up to ~3 steps off, and the correction moment's
    # 1-step slip on top tripped the 4-step following-error FAULT before the moment
    # (4.011 steps, 3 tries in a row, once in a full suite: the slips of missed tries added
    # up, each within the widened tolerance; a slip is now past it, stop_moments.slip_steps,
    # and the positioning walk checks no correction is missed). The monitor itself is tested
    # at the shipped limit in test_procedure_flow.py (a stalled motor mid-move) and its
    # threshold logic in tests/procedure/test_safety.py.
    # For the same reason they zero every joint at once (tests/conftest.py); the
    # calibration walk stops the shipped order's every group.
    procedure = cfg.procedure.model_copy(
        update={
            "following_error_max_steps": 6.0,
            **(
                {} if squaring else {"square_overdrive_steps": 0, "calibration_order": [ALL_JOINTS]}
            ),
        }
    )
    d = Daemon(cfg.model_copy(update={"procedure": procedure}))
    await d.start()
    b = StopBench(d, np.random.default_rng(11), WATCH_S)
    try:
        yield b
    finally:
        await b.close()
        await d.stop()


def test_the_walk_covers_every_state_from_which_the_table_moves_the_robot() -> None:
    # The states a motion trigger leads to are exactly the states walked here.
    moving = {t.target for t in TABLE if t.trigger in ("calibrate", "approve", "identify")}
    assert moving == set(MOMENTS)


def _judge(trials: list[Trial]) -> list[str]:
    bad = []
    for t in trials:
        where = f"{t.state}/{t.moment}/{t.interface}"
        if t.failure is not None:
            bad.append(f"{where}: {t.failure}")
        elif t.steps_after_stop or t.motors_moved_after_stop:
            bad.append(
                f"{where}: {t.steps_after_stop} valve steps after the stop was acknowledged, "
                f"true motors moved: {t.motors_moved_after_stop} {t.moved or ''}"
            )
        elif t.latched is None or not t.latched.strip():
            bad.append(f"{where}: latched without a cause")
    return bad


async def _walk(bench: StopBench, state: State) -> list[Trial]:
    trials = []
    for moment in MOMENTS[state]:
        for interface in INTERFACES:
            try:
                trials.append((await bench.trial_retrying(state, moment, interface))[0])
            except Exception as exc:  # reported with the others, not the first only
                trials.append(Trial(state.value, moment, interface, failure=repr(exc)))
                await bench.recover()
    return trials


@pytest.mark.asyncio
async def test_stop_during_calibration_stops_every_motor_from_every_interface(
    bench: StopBench,
) -> None:
    trials = await _walk(bench, State.CALIBRATING)
    bad = _judge(trials)
    assert not bad, "\n".join(bad)
    assert len(trials) == len(MOMENTS[State.CALIBRATING]) * len(INTERFACES)
    d = bench.d
    # No calibration result was journaled or applied after any of those stops, and the
    # calibration's own view names what ended it (the last trial's task failure).
    assert d.service.calibration is None
    assert d.service.calibration_error == "calibration ended by bench.crash: " + (
        "RuntimeError: bench: a supervised task failed"
    )
    records = await d.journal.query(kind="calibration")
    assert [r.kind for r in records if r.kind == "calibration.result"] == []
    # Every stop went through the one shutdown path and named its source.
    shutdowns = await d.journal.query(kind="shutdown", limit=1000)
    sources = {r.payload["source"] for r in shutdowns}
    assert {"rest", "igtl", "view", "estop_input", "bench.crash"} <= sources


@pytest.mark.asyncio
async def test_stop_during_identification_stops_every_motor_from_every_interface(
    bench: StopBench,
) -> None:
    await simrun.calibrate(bench.d)
    trials = await _walk(bench, State.IDENTIFYING)
    bad = _judge(trials)
    assert not bad, "\n".join(bad)
    assert len(trials) == len(MOMENTS[State.IDENTIFYING]) * len(INTERFACES)
    # No identification outlived its stop: none was saved, and what ended the last one is
    # on record.
    runner = bench.d.service.identification
    assert runner is not None and runner.last is None
    records = await bench.d.journal.query(kind="identification", limit=100)
    assert [r.kind for r in records if r.kind == "identification.result"] == []


@pytest.mark.asyncio
async def test_stop_with_a_needle_held_for_identification_lets_it_go(bench: StopBench) -> None:
    """The needle line's poses hold a needle in the guides (the simulator's hand): a STOP
    while one is held stops every motor, and the hand takes the needle out; the robot never
    moves with one in (each pose's needle leaves before the next move)."""
    d = bench.d
    await simrun.calibrate(d)
    runner = d.service.identification
    assert runner is not None and runner.needle_skipped() == ""
    truth_at_load = None
    await runner.start("bench")
    async with asyncio.timeout(60.0):
        while truth_at_load is None:
            truth = await bench.sim.truth()
            if truth["needle_push_mm"] is not None:
                truth_at_load = truth
            await asyncio.sleep(0.02)
    r = await bench.client.post("/api/v1/stop", json={"reason": "needle held"})
    assert r.status_code == 200 and r.json()["state"] == "ESTOP"
    racks = [m["rack_steps"] for m in (await bench.sim.truth())["motors"]]
    async with asyncio.timeout(5.0):  # the simulator's truth, polled: another process
        while True:
            if (await bench.sim.truth())["needle_push_mm"] is None:
                break
            await asyncio.sleep(0.05)
    await asyncio.sleep(0.5)
    assert [m["rack_steps"] for m in (await bench.sim.truth())["motors"]] == racks
    # Held where the robot stood still: the motors had not moved since it was loaded.
    assert [m["rack_steps"] for m in truth_at_load["motors"]] == racks
    assert runner.last is None


@pytest.mark.asyncio
async def test_stop_during_positioning_stops_every_motor_from_every_interface(
    bench: StopBench,
) -> None:
    await simrun.calibrate(bench.d)
    trials = await _walk(bench, State.POSITIONING)
    bad = _judge(trials)
    assert not bad, "\n".join(bad)
    # Every slip was seen as lost steps and corrected: a correction moment missed because
    # the robot was declared POSITIONED is a loss the check let through (a 1-step slip on
    # this robot: 9 tries for 5 trials). A miss for another cause (the state left for FAULT:
    # a freshness watchdog on a loaded machine) is the trial's to run again.
    let_through = [
        why for moment, why in bench.misses if moment == "correction" and " for POSITIONED " in why
    ]
    assert let_through == [], let_through
    # No positioning task outlived its stop to act on the next plan: a plan reached (a trial
    # whose move ended before its moment, run again) is always the plan last approved.
    records = await bench.d.journal.query(kind="procedure.transition", limit=5000)
    approved = None
    for r in records:
        cause = r.payload["cause"]
        if r.payload["trigger"] == "approve":
            approved = cause.split()[1]
        elif r.payload["trigger"] == "positioning_done":
            assert cause == f"plan {approved} reached", cause


@pytest.mark.asyncio
async def test_a_stale_positioning_task_never_acts_on_the_next_plan(bench: StopBench) -> None:
    """The issue's case: STOP during positioning to A, reset, approve B: B is reached by
    B's own move and check, never declared by A's task."""
    d = bench.d
    await simrun.calibrate(d)
    for _ in range(2):
        await bench.trial(State.POSITIONING, "camera", "rest")
        await bench.ready_for(State.POSITIONING)
        plan = await d.service.submit_target("robot", (5.0, 5.0, -35.0), None, None, "test")
        await d.service.approve(plan.plan_id, "test")
        reached = await simrun.wait_state(d, State.POSITIONING, 60.0)
        assert reached == State.POSITIONED, await simrun.why(d)
        last = (await d.journal.query(kind="procedure.transition", limit=5000))[-1]
        assert last.payload["cause"] == f"plan {plan.plan_id} reached"
        assert d.service.last_position is not None
        await d.service.submit_target("robot", (0.0, 0.0, -30.0), None, None, "test")
        assert d.state not in LATCHED


@pytest.mark.asyncio
async def test_the_walk_sees_motion_when_nothing_stops_it(bench: StopBench) -> None:
    """The control: with nothing sent at the moment, the same measurement sees the robot go
    on moving and nothing latched (a judge that passes everything would pass this too)."""
    t = await bench.trial(State.CALIBRATING, "move", "none")
    assert t.steps_after_stop and t.steps_after_stop > 0
    assert t.motors_moved_after_stop is True
    assert _judge([t]) != []
    await bench.d.service.emergency_stop("end of the control", "test")
