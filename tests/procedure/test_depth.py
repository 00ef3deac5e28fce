"""Live depth from the needle-hub marker: the median of the last frames, never a stale one."""

from __future__ import annotations

import math

import pytest

from needled.events import EventBus
from needled.procedure.depth import MAX_AGE_S, LiveDepth
from needled.vision.measure import JointReading
from needled.vision.pipeline import JointMeasurement

HUB = "Joint_4_1"


def _frame(
    t_s: float, q_m: float | None, with_hub: bool = True, hidden: tuple[str, ...] = ()
) -> JointMeasurement:
    readings = [JointReading("Joint_0", 0.1, 1e-4, True, 100.0, 0.1, 1, True)]
    if with_hub:
        valid = q_m is not None
        q = q_m if q_m is not None else math.nan
        coasted = "Joint_3_1" in hidden or HUB in hidden
        readings.append(JointReading(HUB, q, 6e-4, False, 60.0, 0.6, 1, valid, coasted))
    return JointMeasurement(0, t_s, 30.0, 5.0, tuple(readings), (), (), hidden)


def test_no_hub_pair_means_not_configured_and_no_reading() -> None:
    depth = LiveDepth(EventBus(), HUB)
    depth.take(_frame(10.0, None, with_hub=False))
    assert depth.frames == 1 and not depth.configured
    assert depth.latest(10.0) is None


def test_the_median_of_the_last_frames_and_nothing_once_stale() -> None:
    depth = LiveDepth(EventBus(), HUB)
    for k, q in enumerate([0.010, 0.011, 0.050, 0.012, 0.013]):  # one misread among them
        depth.take(_frame(10.0 + k / 30.0, q))
    depth.take(_frame(10.2, None))  # the hub hidden this frame: not a reading
    depth.take(_frame(10.21, 0.012, hidden=(HUB,)))  # a prediction of the hub: nor this
    got = depth.latest(10.2)
    assert depth.configured and got is not None
    assert got.q_m == pytest.approx(0.012) and got.frames == 5
    assert got.sigma_m == pytest.approx(6e-4)
    newest = 10.0 + 4 / 30.0
    assert depth.latest(newest + MAX_AGE_S + 0.01) is None  # the needle may have moved since


def test_a_predicted_reference_with_the_hub_seen_is_a_reading() -> None:
    depth = LiveDepth(EventBus(), HUB)
    depth.take(_frame(10.0, 0.02, hidden=("Joint_3_1",)))
    got = depth.latest(10.0)
    assert got is not None and got.q_m == pytest.approx(0.02)
