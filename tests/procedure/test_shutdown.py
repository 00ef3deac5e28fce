"""The one shutdown path: its order, its task ending, its record."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from needled.events import EventBus
from needled.journal import Journal
from needled.procedure.machine import ProcedureMachine, State
from needled.procedure.shutdown import ShutdownPath


class _Rig:
    """Records the order of the shutdown's steps; a 'calibration' task that would move."""

    def __init__(self, machine: ProcedureMachine) -> None:
        self.machine = machine
        self.order: list[str] = []
        self.task: asyncio.Task[None] | None = None
        self.moved_after_stop = False

    def latch(self, cause: str) -> None:
        self.order.append(f"latch motion in {self.machine.state.value}")

    async def halt(self, cause: str) -> None:
        self.order.append("STOP")

    async def end_task(self) -> None:
        assert self.task is not None
        self.task.cancel()
        await asyncio.gather(self.task, return_exceptions=True)
        self.order.append("task ended")

    async def calibration(self) -> None:
        try:
            await asyncio.sleep(10)  # a camera reading...
            self.moved_after_stop = True  # ...then the next move, which must never come
        except asyncio.CancelledError:
            self.order.append("task cancelled")
            raise


async def _rig(tmp_path: Path) -> tuple[Journal, ProcedureMachine, _Rig, ShutdownPath]:
    journal = Journal(tmp_path / "j.sqlite3")
    await journal.start()
    m = ProcedureMachine(journal, EventBus())
    await m.fire("calibrate", "test")
    rig = _Rig(m)
    rig.task = asyncio.get_running_loop().create_task(rig.calibration())
    return journal, m, rig, ShutdownPath(m, journal, rig, rig.end_task)


@pytest.mark.asyncio
async def test_latch_state_then_motion_then_stop_then_end_the_task_then_journal(
    tmp_path: Path,
) -> None:
    journal, _m, rig, path = await _rig(tmp_path)
    await asyncio.sleep(0)
    await path("estop", "STOP pressed", "rest", details={"address": "127.0.0.1:1"})
    assert rig.order == ["latch motion in ESTOP", "STOP", "task cancelled", "task ended"]
    assert not rig.moved_after_stop
    records = await journal.query(kind="shutdown")
    assert [r.payload["cause"] for r in records] == ["rest: STOP pressed"]
    assert records[0].payload["details"] == {"address": "127.0.0.1:1"}
    # The transition record is there too, before the shutdown's.
    kinds = [r.kind for r in await journal.query()]
    assert kinds.index("procedure.transition", 1) < kinds.index("shutdown")
    await journal.stop()


@pytest.mark.asyncio
async def test_a_synchronous_trip_latches_before_it_returns(tmp_path: Path) -> None:
    """From a callback (a crashed task's done-callback, a thread's hand-over): latched at
    once, the rest follows in the returned task."""
    journal, m, rig, path = await _rig(tmp_path)
    task = path.trip("fault", "task crashed", "vision", position_lost=True)
    assert m.state == State.FAULT and m.latched_reason == "vision: task crashed"
    assert rig.order == ["latch motion in FAULT"]
    assert m.position_known is False
    await task
    assert rig.order[-1] == "task ended"
    await path.settled()
    assert (await m.reset("clinician")).state == "UNCALIBRATED"
    await journal.stop()


@pytest.mark.asyncio
async def test_a_caller_cancelled_meanwhile_does_not_cut_the_shutdown_short(
    tmp_path: Path,
) -> None:
    """The task that reports its own failure is the task the shutdown ends: it is
    cancelled while it waits, and the shutdown still completes."""
    journal, _m, rig, path = await _rig(tmp_path)
    rig.task.cancel()  # type: ignore[union-attr]

    async def failing_task() -> None:
        await path("fault", "positioning failed", "positioning")

    rig.task = asyncio.get_running_loop().create_task(failing_task())
    await asyncio.gather(rig.task, return_exceptions=True)
    await path.settled()
    assert rig.order[-1] == "task ended"
    assert [r.payload["cause"] for r in await journal.query(kind="shutdown")] == [
        "positioning: positioning failed"
    ]
    await journal.stop()
