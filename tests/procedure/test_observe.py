"""Averaged camera readings: fresh frames only, outlying frames left out."""

from __future__ import annotations

import asyncio
import dataclasses
import math
from typing import Any

import pytest

from needled.events import EventBus
from needled.procedure.observe import Averaged, JointObserver, MeasurementError
from needled.vision.measure import JointReading
from needled.vision.pipeline import VISION_JOINTS, JointMeasurement


def _frame(
    seq: int, capture_s: float, q_m: float | None, drift_m: float = math.nan
) -> JointMeasurement:
    valid = q_m is not None
    r = JointReading("Joint_3_1", q_m or 0.0, 1e-5, False, None, None, 2, valid, False, drift_m)
    hidden = () if valid else ("Ref_2",)
    return JointMeasurement(seq, capture_s, 30.0, 2.0, (r,), ("Joint_3_1",), (), hidden)


async def _publish(bus: EventBus, values: list[float | None], start_s: float) -> None:
    for k, q in enumerate(values):
        await asyncio.sleep(0.005)
        bus.publish(VISION_JOINTS, _frame(k, start_s + 1.0 + 0.001 * k, q))


@pytest.mark.asyncio
async def test_one_outlying_frame_does_not_move_the_mean() -> None:
    bus = EventBus()
    obs = JointObserver(bus)
    now = asyncio.get_running_loop().time()
    # 14 frames near 5.000 mm, one at 5.800 mm (a half-hidden marker's centroid).
    values: list[float | None] = [5.0e-3 + 1e-6 * ((k % 5) - 2) for k in range(14)]
    values.insert(7, 5.8e-3)
    task = asyncio.create_task(obs.measure(["Joint_3_1"], 15, 2.0, settle_s=0.0))
    await _publish(bus, values, now)
    got = (await task)["Joint_3_1"]
    assert got.rejected == 1 and got.frames == 14
    assert abs(got.value - 5.0e-3) < 1e-6  # a plain mean would be 5.053 mm


@pytest.mark.asyncio
async def test_frames_exposed_before_the_request_and_invalid_ones_are_skipped() -> None:
    bus = EventBus()
    obs = JointObserver(bus)
    now = asyncio.get_running_loop().time()
    task = asyncio.create_task(obs.measure(["Joint_3_1"], 3, 2.0, settle_s=0.5))
    await asyncio.sleep(0)
    for k, q in enumerate([9e-3, 9e-3]):  # exposed before the robot settled
        bus.publish(VISION_JOINTS, _frame(k, now, q))
    await _publish(bus, [None, 2e-3, 2e-3, None, 2e-3], now)
    got = (await task)["Joint_3_1"]
    assert got.frames == 3 and abs(got.value - 2e-3) < 1e-12


@pytest.mark.asyncio
async def test_a_hidden_marker_is_a_clear_failure() -> None:
    bus = EventBus()
    task = asyncio.create_task(JointObserver(bus).measure(["Joint_3_1"], 3, 0.2, 0.0))
    await _publish(bus, [None] * 5, asyncio.get_running_loop().time())
    with pytest.raises(MeasurementError, match=r"Joint_3_1 .*markers not seen: Ref_2"):
        await task


@pytest.mark.asyncio
async def test_a_sequential_reading_ends_when_answered_and_not_before_its_minimum() -> None:
    bus = EventBus()
    obs = JointObserver(bus)
    now = asyncio.get_running_loop().time()
    shown: list[int] = []

    def answered(seen: dict[str, Averaged]) -> bool:
        shown.append(seen["Joint_3_1"].frames)
        return seen["Joint_3_1"].frames >= 8

    values: list[float | None] = [5.0e-3 + 1e-6 * k for k in range(15)]
    task = asyncio.create_task(
        obs.measure(["Joint_3_1"], 15, 2.0, settle_s=0.0, answered=answered, min_frames=5)
    )
    await _publish(bus, values, now)
    got = (await task)["Joint_3_1"]
    assert shown == [5, 6, 7, 8]  # looked at after each frame from the fifth on
    assert got.frames == 8
    assert got.value == pytest.approx(5.0e-3 + 3.5e-6)  # the mean of the first eight


@pytest.mark.asyncio
async def test_a_sequential_reading_never_answered_takes_every_frame() -> None:
    bus = EventBus()
    obs = JointObserver(bus)
    now = asyncio.get_running_loop().time()
    task = asyncio.create_task(
        obs.measure(["Joint_3_1"], 6, 2.0, settle_s=0.0, answered=lambda _: False, min_frames=3)
    )
    await _publish(bus, [2e-3] * 9, now)
    assert (await task)["Joint_3_1"].frames == 6


@pytest.mark.asyncio
async def test_a_sequential_reading_is_not_answered_until_its_minimum_is_kept() -> None:
    bus = EventBus()
    obs = JointObserver(bus)
    now = asyncio.get_running_loop().time()
    # The third frame is an outlier (left out): five frames taken keep only four, so the
    # first look comes at the sixth.
    values: list[float | None] = [3e-3, 3e-3 + 1e-7, 3.9e-3, 3e-3 - 1e-7, 3e-3, 3e-3, 3e-3]
    shown: list[tuple[int, int]] = []

    def answered(seen: dict[str, Averaged]) -> bool:
        shown.append((seen["Joint_3_1"].frames, seen["Joint_3_1"].rejected))
        return True

    task = asyncio.create_task(
        obs.measure(["Joint_3_1"], 15, 2.0, settle_s=0.0, answered=answered, min_frames=5)
    )
    await _publish(bus, values, now)
    got = (await task)["Joint_3_1"]
    assert shown == [(5, 1)]
    assert (got.frames, got.rejected) == (5, 1)


@pytest.mark.asyncio
async def test_the_model_sigma_is_the_drift_one_on_an_identified_robot() -> None:
    # What a lost-step check allows (position.lost_step_tolerance): a reading's error
    # against the counts, the fit's residual once identified, its own sigma before.
    for drift_m, expected_m in ((2e-6, 2e-6), (math.nan, 1e-5)):
        bus = EventBus()
        now = asyncio.get_running_loop().time()
        task = asyncio.create_task(JointObserver(bus).measure(["Joint_3_1"], 3, 2.0, 0.0))
        for k in range(3):
            await asyncio.sleep(0.005)
            bus.publish(VISION_JOINTS, _frame(k, now + 1.0 + 0.001 * k, 4e-3, drift_m))
        assert (await task)["Joint_3_1"].model_sigma == pytest.approx(expected_m)


@pytest.mark.asyncio
async def test_a_reading_two_values_fit_is_taken_at_the_one_near_where_the_joint_is() -> None:
    # A folded marker pair alone fits the middle slider at -20 and -26 mm: not a reading on
    # its own, one where the MCU's count says the joint is near -19.5 mm (within 2.5 mm).
    def ambiguous(k: int, capture_s: float) -> JointMeasurement:
        r = JointReading(
            "Joint_3_1", -0.026, 1e-4, False, None, None, 1, False, branches=(-0.026, -0.020)
        )
        return JointMeasurement(k, capture_s, 30.0, 2.0, (r,), ("Joint_3_1",), (), ("Ref_2",))

    for near, expected in (({"Joint_3_1": (-0.0195, 0.0025)}, -0.020), (None, None)):
        bus = EventBus()
        now = asyncio.get_running_loop().time()
        task = asyncio.create_task(
            JointObserver(bus).measure(["Joint_3_1"], 3, 0.3, settle_s=0.0, near=near)
        )
        for k in range(5):
            await asyncio.sleep(0.005)
            bus.publish(VISION_JOINTS, ambiguous(k, now + 0.001 * (k + 1)))
        if expected is None:
            with pytest.raises(MeasurementError, match="Joint_3_1"):
                await task
        else:
            assert (await task)["Joint_3_1"].value == pytest.approx(expected)


async def _measured_over(
    frames: list[JointMeasurement], timeout_s: float, **kw: Any
) -> dict[str, Averaged]:
    """Joint_1_2 measured over 3 of ``frames``, published one at a time from now."""
    bus = EventBus()
    now = asyncio.get_running_loop().time()
    task = asyncio.create_task(
        JointObserver(bus).measure(["Joint_1_2"], 3, timeout_s, settle_s=0.0, **kw)
    )
    for k, m in enumerate(frames):
        await asyncio.sleep(0.005)
        bus.publish(VISION_JOINTS, dataclasses.replace(m, seq=k, capture_s=now + 0.001 * (k + 1)))
    return await task


@pytest.mark.asyncio
async def test_frames_less_sure_than_the_callers_bound_do_not_count() -> None:
    # Two-pair readings of 0.6 mm sigma at 2.0 mm, lone-pair ones of 2 mm sigma at 6.7 mm
    # in between (a marker hidden): bounded at 1.25 mm, the mean is the two-pair one; with
    # only the lone-pair frames, a clear failure that says why.
    def frame(q: float, sigma: float) -> JointMeasurement:
        r = JointReading("Joint_1_2", q, sigma, False, None, None, 1, True)
        return JointMeasurement(0, 0.0, 30.0, 2.0, (r,), ("Joint_1_2",), (), ())

    bound = {"Joint_1_2": 1.25e-3}
    two, lone = frame(2e-3, 6e-4), frame(6.7e-3, 2e-3)
    got = (await _measured_over([two, lone, two, two], 0.3, max_sigma=bound))["Joint_1_2"]
    assert got.frames == 3 and got.value == pytest.approx(2e-3)
    with pytest.raises(MeasurementError, match="5 of them too uncertain"):
        await _measured_over([lone] * 5, 0.2, max_sigma=bound)
