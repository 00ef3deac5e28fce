from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from pathlib import Path
from types import SimpleNamespace

import pytest

from needled.events import EventBus
from needled.journal import Journal
from needled.kinematics.steps import StepModel
from needled.lagprobe import LoopLagProbe
from needled.procedure.machine import ProcedureMachine, State
from needled.procedure.position import camera_counts
from needled.procedure.safety import (
    FreshnessMonitor,
    LoopLagMonitor,
    Monitor,
    SafetyMonitors,
    ThresholdMonitor,
)
from needled.procedure.settings import ProcedureConfig
from needled.procedure.shutdown import ShutdownPath
from needled.procedure.watch import Watch

Halt = Callable[[str], Awaitable[None]]


class _Motion:
    """The shutdown path's motion side, recording; ``halt`` is the test's."""

    def __init__(self, machine: ProcedureMachine, halt: Halt) -> None:
        self._machine = machine
        self._halt = halt
        self.latched: list[str] = []

    def latch(self, cause: str) -> None:
        assert self._machine.state == State.FAULT  # the procedure is latched first
        self.latched.append(cause)

    async def halt(self, cause: str) -> None:
        assert self.latched  # motion is latched before the STOP goes out
        await self._halt(cause.split(": ", 1)[1])


def _safety(
    m: ProcedureMachine,
    journal: Journal,
    halt: Halt,
    monitors: list[Monitor],
    period_ms: float = 20,
) -> SafetyMonitors:
    async def no_task() -> None:
        return None

    path = ShutdownPath(m, journal, _Motion(m, halt), no_task)

    async def trip(reason: str, source: str, position_lost: bool) -> None:
        await path("fault", reason, source, position_lost=position_lost)

    return SafetyMonitors(m, trip, monitors, period_ms)


async def _moving_machine(tmp_path: Path) -> tuple[Journal, ProcedureMachine]:
    journal = Journal(tmp_path / "j.sqlite3")
    await journal.start()
    m = ProcedureMachine(journal, EventBus())
    await m.fire("calibrate", "test")  # CALIBRATING: a moving state
    return journal, m


@pytest.mark.asyncio
async def test_stale_feed_during_motion_halts_then_latches_fault(tmp_path: Path) -> None:
    journal, m = await _moving_machine(tmp_path)
    halted: list[str] = []

    async def halt(reason: str) -> None:
        assert m.state == State.FAULT  # latched first: nothing can start while halting
        halted.append(reason)

    last = [0.0]
    mon = FreshnessMonitor("camera", lambda: last[0], max_age_ms=100, what="camera frame")
    safety = _safety(m, journal, halt, [mon], period_ms=5)
    assert safety.check_once(0.05) is None
    tripped = safety.check_once(0.25)
    assert tripped == (mon, "camera frame is 250 ms old (limit 100 ms)")
    await safety.shutdown(tripped[1], tripped[0].name)
    assert halted == ["camera frame is 250 ms old (limit 100 ms)"]
    assert m.state == State.FAULT and m.latched_reason == "camera: " + halted[0]
    records = await journal.query(kind="procedure.transition")
    assert records[-1].payload["to"] == "FAULT"
    await journal.stop()


@pytest.mark.asyncio
async def test_monitors_only_apply_in_their_states(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "j.sqlite3")
    await journal.start()
    m = ProcedureMachine(journal, EventBus())  # UNCALIBRATED: nothing moves

    async def halt(reason: str) -> None:
        raise AssertionError("must not halt")

    mon = FreshnessMonitor("camera", lambda: None, max_age_ms=100, what="camera frame")
    assert _safety(m, journal, halt, [mon]).check_once(10.0) is None
    await journal.stop()


@pytest.mark.asyncio
async def test_failed_halt_still_latches_fault(tmp_path: Path) -> None:
    journal, m = await _moving_machine(tmp_path)

    async def halt(reason: str) -> None:
        raise ConnectionError("serial link down")

    safety = _safety(m, journal, halt, [])
    with pytest.raises(ConnectionError):
        await safety.shutdown("link lost", "link")
    assert m.state == State.FAULT
    # The shutdown is journaled with its cause even though the STOP failed.
    records = await journal.query(kind="shutdown")
    assert records[-1].payload["cause"] == "link: link lost"
    await journal.stop()


@pytest.mark.asyncio
async def test_run_loop_trips_on_threshold_and_lag(tmp_path: Path) -> None:
    journal, m = await _moving_machine(tmp_path)
    halts: list[str] = []

    async def halt(reason: str) -> None:
        halts.append(reason)

    error = [0.1]
    follow = ThresholdMonitor(
        "following", lambda: error[0], 0.5, "following error", "mm", position_lost=True
    )
    probe = LoopLagProbe(interval_ms=10)
    lag = LoopLagMonitor(probe, limit_ms=50)
    safety = _safety(m, journal, halt, [lag, follow], period_ms=5)
    task = asyncio.create_task(safety.run())
    await asyncio.sleep(0.03)
    assert halts == []
    error[0] = 0.8
    await asyncio.sleep(0.05)
    task.cancel()
    assert halts == ["following error 0.800 mm exceeds 0.500 mm"]
    assert m.state == State.FAULT
    # The motors are not where they were counted: the reset must not trust the zero.
    assert m.position_known is False
    assert (await m.reset("clinician")).state == "UNCALIBRATED"
    probe.record(80.0)
    m2 = ProcedureMachine(journal, EventBus())
    await m2.fire("calibrate", "t")
    assert _safety(m2, journal, halt, [lag]).check_once(0.0) == (
        lag,
        "event-loop lag 80.0 ms exceeds 50.0 ms during motion",
    )
    # A lag trip stops the robot where it was counted: the zero survives the reset.
    m3 = ProcedureMachine(journal, EventBus())
    for trigger in ("calibrate", "calibration_done", "plan", "approve"):
        await m3.fire(trigger, "t")
    await _safety(m3, journal, halt, [lag]).shutdown("lag", "loop_lag")
    assert (await m3.reset("clinician")).state == "READY"
    await journal.stop()


def test_a_threshold_trip_says_where_its_value_came_from() -> None:
    value = [0.1]
    m = ThresholdMonitor(
        "following",
        lambda: value[0],
        4.0,
        "following error",
        "steps",
        detail=lambda: f"channel 2: camera {value[0] + 100:.1f}, MCU 100",
    )
    assert m.check(0.0) is None  # below the limit: no reason, with or without a detail
    value[0] = 42.5
    assert m.check(0.0) == (
        "following error 42.500 steps exceeds 4.000 steps (channel 2: camera 142.5, MCU 100)"
    )


def test_the_following_error_allows_for_the_camera_own_error(steps: StepModel) -> None:
    """A gap the camera's model error can explain (2.5 of its sigmas) is not a lost step: it
    counts only beyond that, so a robot read to a step a sigma does not trip at 4 steps,
    and a robot read exactly trips as before."""
    controller = SimpleNamespace(steps=steps, calibrated=True, declared_at_s=0.0)
    watch = Watch(
        ProcedureConfig(),
        None,  # type: ignore[arg-type]
        SimpleNamespace(controller=controller, connected=True),  # type: ignore[arg-type]
        EventBus(),
        None,  # type: ignore[arg-type]
        None,  # type: ignore[arg-type]
        camera=True,
    )
    channel, spec = next((c, s) for c, s in steps.channels.items() if s.joint == "Joint_0")
    q = 0.2
    seen = camera_counts(steps, {"Joint_0": q})[channel]
    mcu = round(seen) - 5  # the camera sees the joint ~5 steps past the MCU's count
    watch.mcu_history.append((10.0, {channel: mcu}))
    watch.latest_seen = (10.01, {"Joint_0": q})
    gap = abs(seen - mcu)
    assert watch.following_error_steps() == pytest.approx(gap)  # no sigma: all of it
    watch.latest_sigma = {"Joint_0": 0.87 * spec.step}  # read to 0.87 steps, 1 sigma
    assert watch.following_error_steps() == pytest.approx(gap - 2.5 * 0.87)
    assert "allowance 2.2 steps" in watch.following_error_detail()
    watch.latest_sigma = {"Joint_0": 3.0 * spec.step}  # the whole gap explained: none left
    assert watch.following_error_steps() == 0.0
