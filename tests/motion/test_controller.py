"""MotionController against the simulated MCU and motors (in memory)."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import pytest

from needled.motion.controller import MotionController, MotionError, MotionLatched, MoveStopped
from needled.sim.mcu import SimMcu

from .helpers import FAST, memory_link, sim_mcu, step_model


@asynccontextmanager
async def rig(seed: int = 1, **motors: object) -> AsyncIterator[tuple[MotionController, SimMcu]]:
    mcu = sim_mcu(seed, **motors)
    await mcu.start(pty=False)
    link = memory_link(mcu)
    ctl = MotionController(FAST, link, step_model())
    await link.start()
    await ctl.start()
    try:
        await link.wait_connected(2)
        await asyncio.sleep(0.15)  # limits pushed for the new session
        yield ctl, mcu
    finally:
        await ctl.stop()
        await link.stop()
        await mcu.stop()


def truth_steps(mcu: SimMcu) -> dict[int, tuple[int, ...]]:
    return {c: mcu.motors.true_steps(c) for c in range(4)}


@pytest.mark.asyncio
async def test_move_steps_reaches_targets_together() -> None:
    async with rig(lost_step_probability=0.0) as (ctl, mcu):
        before = truth_steps(mcu)
        res = await ctl.move_steps({0: 12, 1: -6, 3: 3}, rate_hz=30.0)
        assert res.reported_steps == {0: 12, 1: -6, 3: 3}
        assert ctl.status().commanded_steps == {0: 12, 1: -6, 2: 0, 3: 3}
        after = truth_steps(mcu)
        assert [a - b for a, b in zip(after[0], before[0], strict=True)] == [12]
        assert [a - b for a, b in zip(after[1], before[1], strict=True)] == [-6, -6]
        rates = {f["channel"]: f["rate_chz"] for _, n, f in mcu.logic.executed if n == "MOVE"}
        # Scaled so every channel finishes together: rate ∝ distance.
        assert rates == {0: 3000, 1: 1500, 3: 750}


@pytest.mark.asyncio
async def test_joint_moves_need_calibration_then_land_on_truth() -> None:
    async with rig(lost_step_probability=0.0) as (ctl, mcu):
        with pytest.raises(MotionError, match="not calibrated"):
            await ctl.move_to_joints(
                {"Joint_0": 0.0, "Joint_1_1": 0, "Joint_1_2": 0, "Joint_3_1": 0}
            )
        # A perfect calibration: declare the simulator's true steps (first motor of a pair).
        await ctl.declare_position({c: mcu.motors.true_steps(c)[0] for c in range(4)})
        assert ctl.calibrated and not ctl.position_lost
        target = {"Joint_0": 0.05, "Joint_1_1": 0.004, "Joint_1_2": -0.003, "Joint_3_1": 0.002}
        await ctl.move_to_joints(target)
        truth = {t.joint: t.position for t in mcu.motors.truth() if t.motor == 0}
        for joint, value in target.items():
            assert truth[joint] == pytest.approx(value, abs=step_model().step_size(joint) / 2)
        with pytest.raises(MotionError, match="outside"):
            await ctl.move_to_joints({**target, "Joint_1_1": 0.05})


@pytest.mark.asyncio
async def test_halt_mid_move_holds() -> None:
    async with rig() as (ctl, _mcu):
        move = asyncio.create_task(ctl.move_steps({3: 40}, rate_hz=8.0))
        await asyncio.sleep(0.3)
        await ctl.halt()
        with pytest.raises(MoveStopped):
            await move
        held = ctl.reported_steps
        assert held is not None and 1 <= held[3] < 40
        await asyncio.sleep(0.3)
        assert ctl.reported_steps == held
        assert ctl.fault is None
        await ctl.move_steps({3: held[3] + 1}, rate_hz=8.0)  # still usable after a STOP


@pytest.mark.asyncio
async def test_halt_between_the_moves_of_a_multi_channel_move_starts_no_further_channel() -> None:
    """STOP landing after the first channel's MOVE: no later channel may start."""
    async with rig(lost_step_probability=0.0) as (ctl, _mcu):
        start = ctl.reported_steps
        assert start is not None
        send = ctl.link.command
        moves = 0

        async def command_then_stop(name: str, **fields: Any) -> Any:
            nonlocal moves
            ack = await send(name, **fields)
            if name == "MOVE":
                moves += 1
                if moves == 1:
                    await ctl.halt()  # the clinician's STOP, between two channel MOVEs
            return ack

        ctl.link.command = command_then_stop  # type: ignore[method-assign]
        with pytest.raises(MoveStopped):
            await ctl.move_steps({0: 20, 1: 20, 3: 20}, rate_hz=8.0)
        assert moves == 1
        await asyncio.sleep(0.5)
        held = ctl.reported_steps
        assert held is not None
        assert [held[c] - start[c] for c in (1, 3)] == [0, 0]
        assert abs(held[0] - start[0]) <= 1  # channel 0 halts after finishing its phase


@pytest.mark.asyncio
async def test_mcu_reset_during_motion_loses_position() -> None:
    async with rig() as (ctl, mcu):
        await ctl.declare_position(dict.fromkeys(range(4), 0))
        move = asyncio.create_task(ctl.move_steps({0: 40}, rate_hz=8.0))
        await asyncio.sleep(0.3)
        mcu.reset()
        with pytest.raises(MotionError):
            await move
        assert ctl.fault is not None and "reset" in ctl.fault
        assert ctl.position_lost and not ctl.calibrated
        with pytest.raises(MotionError, match="fault latched"):
            await ctl.move_steps({0: 1})


@pytest.mark.asyncio
async def test_link_loss_during_motion_is_a_fault() -> None:
    async with rig() as (ctl, mcu):
        await ctl.declare_position(dict.fromkeys(range(4), 0))
        move = asyncio.create_task(ctl.move_steps({2: -30}, rate_hz=8.0))
        await asyncio.sleep(0.3)
        mcu.tx_faults.drop_probability = 1.0  # the MCU goes silent
        with pytest.raises(MotionError):
            await move
        assert ctl.fault is not None and "link lost" in ctl.fault
        assert ctl.position_lost


@pytest.mark.asyncio
async def test_a_move_left_over_from_a_lost_session_is_stopped_on_reconnect() -> None:
    # The link drops mid-move and comes back before the MCU's 500 ms watchdog fires: the
    # STOP sent meanwhile never arrived, and the MCU would finish the move unsupervised.
    async with rig() as (ctl, mcu):
        await ctl.declare_position(dict.fromkeys(range(4), 0))
        move = asyncio.create_task(ctl.move_steps({0: 60}, rate_hz=8.0))
        await asyncio.sleep(0.3)
        for faults in (mcu.rx_faults, mcu.tx_faults):
            faults.drop_probability = 1.0
        with pytest.raises(MotionError):
            await move
        for faults in (mcu.rx_faults, mcu.tx_faults):
            faults.drop_probability = 0.0
        await ctl.link.wait_connected(2)
        await asyncio.sleep(0.3)  # the new session is configured
        held = truth_steps(mcu)
        await asyncio.sleep(0.6)
        assert truth_steps(mcu) == held and held[0][0] < 40  # stopped, far from 60
        assert ctl.link.state is not None and not ctl.link.state.moving


@pytest.mark.asyncio
async def test_a_move_right_after_a_large_correction_is_timed_from_the_new_count() -> None:
    # Positioning re-declares a channel that lost steps and moves again at once; a move
    # timed from the count before SET_ZERO (a stale report) would time out half way.
    async with rig() as (ctl, _mcu):
        await ctl.declare_position(dict.fromkeys(range(4), 0))
        await ctl.declare_position({0: 20})  # 20 steps found lost
        result = await ctl.move_steps({0: 0}, rate_hz=8.0)  # 2.5 s; margin 0.5 s
        assert result.reported_steps == {0: 0}


@pytest.mark.asyncio
async def test_estop_during_motion_latches_until_reset() -> None:
    async with rig() as (ctl, mcu):
        move = asyncio.create_task(ctl.move_steps({1: 30}, rate_hz=8.0))
        await asyncio.sleep(0.3)
        mcu.set_estop(True)
        with pytest.raises(MotionError, match="ESTOP"):
            await move
        with pytest.raises(MotionError, match="ESTOP_ACTIVE"):
            await ctl.reset_fault()
        mcu.set_estop(False)
        await asyncio.sleep(0.05)  # the MCU samples its input every millisecond
        await ctl.reset_fault()
        assert ctl.fault is None
        res = await ctl.move_steps({1: 0}, rate_hz=30.0)
        assert res.reported_steps == {1: 0}


@pytest.mark.asyncio
async def test_refused_channel_stops_the_rest_of_the_move() -> None:
    async with rig() as (ctl, _mcu):
        with pytest.raises(MotionError, match="OUT_OF_RANGE"):
            await ctl.move_steps({0: 30, 1: 999}, rate_hz=8.0)
        await asyncio.sleep(0.2)
        st = await ctl.link.wait_state(lambda s: True, 1.0)
        assert not st.moving and st.stop_reason == "STOP_COMMAND"
        assert abs(st.position_steps[0]) <= 3  # stopped at once, not 30 steps later


@pytest.mark.asyncio
async def test_the_shutdown_latch_refuses_every_move_and_zero_until_reset() -> None:
    """Enforced in the controller, not by its callers: once latched, nothing moves and no
    count changes, whoever asks, until an explicit reset."""
    async with rig(lost_step_probability=0.0) as (ctl, mcu):
        await ctl.declare_position({c: mcu.motors.true_steps(c)[0] for c in range(4)})
        move = asyncio.create_task(ctl.move_steps({3: 30}, rate_hz=8.0))
        await asyncio.sleep(0.3)
        ctl.latch_halt("rest: STOP")  # synchronous: before the STOP frame is even sent
        await ctl.halt()
        with pytest.raises(MoveStopped):
            await move
        held = truth_steps(mcu)
        counts = ctl.reported_steps
        zero_target = {"Joint_0": 0.0, "Joint_1_1": 0.0, "Joint_1_2": 0.0, "Joint_3_1": 0.0}
        for attempt in (
            ctl.move_steps({3: 0}),
            ctl.move_to_joints(zero_target),
            ctl.declare_position({3: 5}),
        ):
            with pytest.raises(MotionLatched, match="rest: STOP"):
                await attempt
        await asyncio.sleep(0.3)
        assert truth_steps(mcu) == held and ctl.reported_steps == counts
        assert ctl.status().halted == "rest: STOP"
        await ctl.reset_fault()
        assert ctl.halted is None
        await ctl.move_steps({3: 0}, rate_hz=30.0)
        assert ctl.reported_steps is not None and ctl.reported_steps[3] == 0


@pytest.mark.asyncio
async def test_a_latch_between_two_set_zeros_loses_the_position() -> None:
    """Half a calibration's zeros set is no zero at all."""
    async with rig(lost_step_probability=0.0) as (ctl, _mcu):
        send = ctl.link.command

        async def command_then_latch(name: str, **fields: Any) -> Any:
            ack = await send(name, **fields)
            if name == "SET_ZERO":
                ctl.latch_halt("fault: test")
            return ack

        ctl.link.command = command_then_latch  # type: ignore[method-assign]
        with pytest.raises(MotionLatched):
            await ctl.declare_position({0: 1, 1: 2, 2: 3, 3: 4})
        assert not ctl.calibrated and ctl.position_lost
        assert ctl.fault == "zero set on only some channels"
