"""The simulated hand: a needle loaded on the skin, pushed at the hand's speed, finished at
the clinician's word, pulled back and let go of (the simulator's control channel)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from needled import config
from needled.kinematics.needle_line_fit import HUB
from needled.sim.control import SimError
from needled.sim.device import SimDevice
from needled.sim.needle import SimNeedle, SimNeedleConfig

PUSH_M = 0.140  # from the top guide: ~40 mm below the skin on a vertical needle
SPEED_MM_S = 20.0


def test_the_hand_pushes_from_the_skin_at_its_speed_and_finishes_on_the_word() -> None:
    cfg = SimNeedleConfig(
        clearance_mm_per_guide=0.0, insertion_depth_error_std_mm=0.0, hand_speed_mm_s=10.0
    )
    needle = SimNeedle(cfg, np.random.default_rng(1))
    top, bottom = np.array([0.0, 0.0, 0.100]), np.array([0.0, 0.0, 0.020])
    held = needle.load(top, bottom, PUSH_M, now_s=5.0)
    assert held.push_m(5.0) == pytest.approx(0.100)  # tip on the skin
    assert held.push_m(6.0) == pytest.approx(0.110)  # 10 mm a second
    assert held.push_m(60.0) == pytest.approx(PUSH_M)  # and no further
    assert needle.finish(5.5)[2] == pytest.approx(-0.040)  # "complete" before it arrived
    needle.withdraw(10.0)
    assert held.push_m(11.0) == pytest.approx(0.130)  # pulled back at the same speed
    needle.unload()
    with pytest.raises(ValueError, match="no needle"):
        needle.finish(12.0)


@pytest.mark.asyncio
async def test_the_simulator_reports_the_hands_push_and_answers_its_truth(
    test_config: config.Config,
) -> None:
    sim_cfg = test_config.sim.model_copy(
        update={"needle": SimNeedleConfig(hand_speed_mm_s=SPEED_MM_S)}
    )
    device = SimDevice(test_config.model_copy(update={"sim": sim_cfg}), None)
    await device.start()
    try:
        client = device.client
        assert client is not None
        assert (await client.truth())["needle_push_mm"] is None  # no needle in the guides
        with pytest.raises(SimError, match="push_from_top_guide_m"):
            await client.request("load_needle", push_from_top_guide_m=2.0, planned_joints={})
        assert (await client.truth())["needle_push_mm"] is None  # refused: nothing loaded
        loaded = await client.request(
            "load_needle", push_from_top_guide_m=PUSH_M, planned_joints={}
        )
        skin_mm = loaded["skin_push_mm"]
        # The top guide ~100 mm above the skin, the needle as tilted as the robot's power-up
        # pose holds it (at most the passive tilt's 0.75 rad: 136 mm).
        assert 99.0 < skin_mm < 137.0
        first = (await client.truth())["needle_push_mm"]
        await asyncio.sleep(0.5)
        second = (await client.truth())["needle_push_mm"]
        # The hand moves at its speed (the requests' own time is in the gap).
        assert 0.4 * SPEED_MM_S <= second - first <= 0.8 * SPEED_MM_S
        done = await client.request(
            "insert_needle", push_from_top_guide_m=PUSH_M, planned_joints={}
        )
        # Finished at the plan's push, off by the hand's depth error (0.1 mm sigma).
        assert abs(done["push_mm"] - PUSH_M * 1e3) < 0.6
        assert done["depth_mm"] == pytest.approx(done["push_mm"] - skin_mm, abs=1e-6)
        assert (await client.truth())["needle_tip_mm"] == done["tip_mm"]
        # The guide holes' truth (benches score the model's line against it): the needle
        # lies in them within their clearance (0.25 mm each), so its tip, ~140 mm from the
        # top hole and ~60 mm past the bottom one, passes within a millimetre of their line.
        guides = await client.request("guides", planned_joints={})
        top, bottom = np.array(guides["top_mm"]), np.array(guides["bottom_mm"])
        axis = (bottom - top) / np.linalg.norm(bottom - top)
        along = np.array(done["tip_mm"]) - top
        assert np.linalg.norm(along - (along @ axis) * axis) < 1.0
        assert along @ axis == pytest.approx(done["push_mm"], abs=0.3)
        with pytest.raises(SimError, match="planned_joints"):
            await client.request("guides", planned_joints=[0.1])
        # The same needle moved to another push and held there (identification's needle
        # line): no new load, so it lies in the holes as it did.
        await client.request("push_needle", push_from_top_guide_m=PUSH_M - 0.02)
        truth = await client.truth()
        assert truth["needle_push_mm"] == pytest.approx((PUSH_M - 0.02) * 1e3)
        with pytest.raises(SimError, match="push_from_top_guide_m"):
            await client.request("push_needle", push_from_top_guide_m=float("nan"))
        await client.request("withdraw_needle")
        await asyncio.sleep(0.3)
        assert (await client.truth())["needle_push_mm"] < done["push_mm"] - 2.0
        await client.request("retract_needle")
        truth = await client.truth()
        assert truth["needle_push_mm"] is None and truth["needle_tip_mm"] is None
        with pytest.raises(SimError, match="no needle"):
            await client.request("push_needle", push_from_top_guide_m=PUSH_M)
    finally:
        device.started_here = True
        await device.stop()


@pytest.mark.asyncio
async def test_the_simulator_answers_where_the_camera_truly_sees_the_needle_hub(
    full_config: config.Config,
) -> None:
    """The markers' truth now (benches score the hub's readings with it): no hub marker
    without a needle; with one held, the hub rides it, 20 mm back along it when held 20 mm
    less deep. Its camera's geometry, never a frame: the camera is on for its spec."""
    device = SimDevice(full_config, None)
    await device.start()
    try:
        client = device.client
        assert client is not None
        before = (await client.request("markers_now"))["markers_camera_mm"]
        assert "Ref_0" in before and HUB not in before
        await client.request("load_needle", push_from_top_guide_m=PUSH_M, planned_joints={})
        await client.request("push_needle", push_from_top_guide_m=PUSH_M)
        deep = np.array((await client.request("markers_now"))["markers_camera_mm"][HUB])
        await client.request("push_needle", push_from_top_guide_m=PUSH_M - 0.02)
        back = np.array((await client.request("markers_now"))["markers_camera_mm"][HUB])
        assert np.linalg.norm(back - deep) == pytest.approx(20.0, abs=0.05)
        # The robot's markers did not move with the needle.
        after = (await client.request("markers_now"))["markers_camera_mm"]
        assert np.allclose(after["Ref_0"], before["Ref_0"])
    finally:
        device.started_here = True
        await device.stop()
