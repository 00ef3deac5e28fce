"""Identification's needle line, as the procedure runs it: a needle is held where the robot
stands still, moved to each push and read, and always taken out before anything moves (a
STOP during a reading too); where no needle can be held, the file says why."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from needled.kinematics.model import RobotModel
from needled.procedure.identify import IdentificationRunner, IdentifySetup
from needled.procedure.settings import IdentifyConfig


class Hand:
    """The simulator's hand, recording what it was asked, in order, beside the readings."""

    def __init__(self, log: list[tuple[Any, ...]]) -> None:
        self.log = log

    async def load(self, planned: dict[str, float], push_m: float, roll_rad: float = 0.0) -> None:
        self.log.append(("load", push_m, roll_rad))

    async def push(self, push_m: float) -> None:
        self.log.append(("push", push_m))

    async def remove(self) -> None:
        self.log.append(("remove",))


class Observer:
    """Each reading: the robot's markers, and the hub wherever the test says it is seen."""

    def __init__(self, log: list[tuple[Any, ...]], hub_seen: list[bool], fail_at: int = -1):
        self.log, self.hub_seen, self.fail_at = log, hub_seen, fail_at

    async def measure_points(self, frames: int, timeout_s: float) -> tuple[dict, dict]:
        k = sum(1 for e in self.log if e[0] == "measure")
        self.log.append(("measure",))
        if k == self.fail_at:
            raise asyncio.CancelledError  # a STOP ends the task mid-reading
        points = {"Joint_0": (1.0, 2.0, 3.0)}
        if self.hub_seen[k]:
            points["Joint_4_1"] = (10.0 + k, 0.0, 400.0)
        return points, {"Joint_0": 0.01}


def _runner(
    hand: Hand | None, observer: Observer, model: Any = None, **identify: Any
) -> IdentificationRunner:
    cfg = SimpleNamespace(identify=IdentifyConfig(**identify), measurement_timeout_s=2.0)
    svc: Any = SimpleNamespace(
        cfg=cfg,
        hand=hand,
        _observer=observer,
        _kin=SimpleNamespace(model=model or RobotModel.load()),
        controller=SimpleNamespace(reported_steps={0: 5, 1: -3, 2: 0, 3: 7}),
    )
    setup = IdentifySetup(Path("unused.json"), camera_calibration="", placement_sigma_mm=0.4)
    return IdentificationRunner(svc, setup)


@pytest.mark.asyncio
async def test_a_needle_is_held_read_at_each_push_and_taken_out() -> None:
    log: list[tuple[Any, ...]] = []
    seen = [False, True, False, True]
    runner = _runner(Hand(log), Observer(log, seen), needle_pushes_mm=[70, 95, 120])
    assert runner.needle_skipped() == ""
    stop, joints, hub = await runner._with_needle(math.pi)
    assert log == [
        ("measure",),
        ("load", 0.07, math.pi),
        ("push", 0.07),
        ("measure",),
        ("push", 0.095),
        ("measure",),
        ("push", 0.12),
        ("measure",),
        ("remove",),
    ]
    # The robot's markers from the reading before the needle was loaded; the hub where it
    # was seen.
    assert set(stop.points_mm) == {"Joint_0"} and dict(stop.counts) == {0: 5, 1: -3, 2: 0, 3: 7}
    assert joints == {"Joint_0": 0.01}
    assert [h.tolist() for h in hub] == [[11.0, 0.0, 400.0], [13.0, 0.0, 400.0]]


@pytest.mark.asyncio
async def test_a_stop_during_a_reading_takes_the_needle_out() -> None:
    log: list[tuple[Any, ...]] = []
    runner = _runner(Hand(log), Observer(log, [False, True, True], fail_at=2))
    with pytest.raises(asyncio.CancelledError):
        await runner._with_needle(0.0)
    assert log[-1] == ("remove",) and log.count(("remove",)) == 1
    assert log.index(("measure",)) < len(log) - 1


def test_where_no_needle_can_be_held_the_reason_is_given() -> None:
    log: list[tuple[Any, ...]] = []
    assert "no hand" in _runner(None, Observer(log, [])).needle_skipped()
    none_asked = _runner(Hand(log), Observer(log, []), needle_poses=0)
    assert "needle_poses = 0" in none_asked.needle_skipped()
    no_hub = _runner(Hand(log), Observer(log, []), SimpleNamespace(markers={"Joint_0": None}))
    assert "no needle-hub marker" in no_hub.needle_skipped()
