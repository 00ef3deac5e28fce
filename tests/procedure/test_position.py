"""Positioning's lost-step handling against a fake robot."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from needled.kinematics.steps import StepModel
from needled.motion.controller import MoveStopped
from needled.procedure import position
from needled.procedure.position import Positioner, PositioningError
from needled.procedure.settings import ProcedureConfig

from .fakes import FakeRobot


async def _run(steps: StepModel, offset: dict[int, float]) -> tuple[FakeRobot, object]:
    robot = FakeRobot(steps, offset)  # the camera sees each channel at count + offset
    plan = SimpleNamespace(steps={0: 10, 1: -12, 2: 6, 3: 20})
    positioner = Positioner(robot, robot, ProcedureConfig())  # type: ignore[arg-type]
    return robot, await positioner.run(plan)  # type: ignore[arg-type]


@pytest.mark.asyncio
async def test_a_coupled_pair_half_a_step_off_is_positioned_not_corrected(
    steps: StepModel,
) -> None:
    # Channel 1 drives two motors; one lost a step, so their mean is 0.5 steps off any
    # count. Stepping both cannot fix that, and correcting it forever faulted a bench run.
    assert len(steps.channels[1].motors) == 2
    robot, result = await _run(steps, {1: -0.52})
    assert robot.declared == []
    assert result.final_deviation_steps[1] == pytest.approx(0.52)  # type: ignore[attr-defined]


@pytest.mark.asyncio
async def test_a_whole_lost_step_is_corrected_on_any_channel(steps: StepModel) -> None:
    robot, result = await _run(steps, {1: -1.02, 3: 1.03})
    assert [set(d) for d in robot.declared] == [{1, 3}]
    assert result.corrections == 2  # type: ignore[attr-defined]
    assert all(abs(d) < 0.1 for d in result.final_deviation_steps.values())  # type: ignore[attr-defined]


@pytest.mark.asyncio
async def test_the_camera_is_told_each_joint_lies_at_its_count(steps: StepModel) -> None:
    # A reading two values fit (a folded marker pair) is taken at the one near the MCU's
    # count: each check says where that is, after the move (the plan's counts again after
    # the correction: the MCU was told the true count and moved back), within a few steps.
    robot, _ = await _run(steps, {1: -1.02})
    assert len(robot.near) == 2
    for near in robot.near:
        for c, n in {0: 10, 1: -12, 2: 6, 3: 20}.items():
            spec = steps.channels[c]
            value, window = near[spec.joint]
            assert value == pytest.approx(spec.to_joint(n))
            assert window == pytest.approx(position.NEAR_WINDOW_STEPS * spec.step)


@pytest.mark.asyncio
async def test_a_channel_that_cannot_be_corrected_fails(steps: StepModel) -> None:
    robot = FakeRobot(steps, {0: 0.9})

    async def stuck(counts: dict[int, int]) -> None:  # the MCU ignores the correction
        robot.declared.append(counts)

    robot.declare_position = stuck  # type: ignore[method-assign]
    plan = SimpleNamespace(steps={0: 10})
    with pytest.raises(PositioningError, match="channel 0 still"):
        await Positioner(robot, robot, ProcedureConfig()).run(plan)  # type: ignore[arg-type]
    assert len(robot.declared) == ProcedureConfig().max_corrections


@pytest.mark.asyncio
async def test_the_legs_move_alone_and_first_then_every_channel(steps: StepModel) -> None:
    robot = FakeRobot(steps, {})
    plan = SimpleNamespace(steps={0: 10, 1: -12, 2: 6, 3: 20})
    stages: list[str] = []
    positioner = Positioner(robot, robot, ProcedureConfig(), stages.append)  # type: ignore[arg-type]
    result = await positioner.run(plan, [{3: 20}])  # type: ignore[arg-type]
    assert robot.moves == [{3: 20}, plan.steps]
    assert stages[0] == "drawing the guides off the electrode they let go of"
    assert stages[1] == "moving to the plan"
    assert result.corrections == 0  # type: ignore[attr-defined]
    assert result.legs == ({3: 20},)  # type: ignore[attr-defined]
    assert result.as_dict()["legs"] == [{"3": 20}]  # type: ignore[attr-defined]


@pytest.mark.asyncio
async def test_a_stop_during_a_leg_ends_the_move_there(steps: StepModel) -> None:
    robot = FakeRobot(steps, {})

    async def stopped(targets: dict[int, int], rate_hz: float | None = None) -> None:
        robot.moves.append(dict(targets))
        raise MoveStopped("STOP pressed")

    robot.move_steps = stopped  # type: ignore[method-assign]
    plan = SimpleNamespace(steps={0: 10, 3: 20})
    with pytest.raises(MoveStopped):
        await Positioner(robot, robot, ProcedureConfig()).run(plan, [{3: 20}])  # type: ignore[arg-type]
    assert robot.moves == [{3: 20}]  # the leg only: nothing commanded after the STOP


@pytest.mark.asyncio
@pytest.mark.parametrize(
    ("offset_steps", "taken", "declared"),
    [
        (0.1, [5], 0),  # clearly in: 0.4 steps from the tolerance, 4 SE = 0.29 at 5 frames
        (0.35, [15], 0),  # borderline: 0.15 from it needs more than 15 frames to be clear
        (0.9, [5, 5], 1),  # clearly a lost step: corrected, then clearly in
    ],
)
async def test_the_check_ends_early_only_where_its_verdict_is_clear(
    steps: StepModel, offset_steps: float, taken: list[int], declared: int
) -> None:
    robot = FakeRobot(steps, {0: offset_steps})
    robot.frame_sigma_steps = 0.16  # ~0.1 mm a frame (config.toml's figure)
    cfg = ProcedureConfig()
    assert (cfg.fine_min_frames, cfg.fine_frames, cfg.clear_margin_sigmas) == (5, 15, 4.0)
    plan = SimpleNamespace(steps={0: 10})
    result = await Positioner(robot, robot, cfg).run(plan)  # type: ignore[arg-type]
    assert robot.taken == taken
    assert len(robot.declared) == declared
    assert list(result.check_frames) == taken  # type: ignore[attr-defined]
