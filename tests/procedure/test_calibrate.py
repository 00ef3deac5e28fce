"""Calibration logic against a fake robot: what it moves, and when it refuses to go on."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import pytest

from needled.kinematics.model import RobotModel
from needled.kinematics.settings import KinematicsConfig
from needled.kinematics.steps import StepModel
from needled.procedure.calibrate import CalibrationError, Calibrator
from needled.procedure.observe import Averaged
from needled.procedure.settings import ProcedureConfig


class FakeRobot:
    """MCU counts from power-up, true positions in steps, and a camera that reads them
    through ``camera`` (true steps -> seen steps, per joint)."""

    def __init__(self, steps: StepModel, true_zero_counts: dict[int, float]) -> None:
        self.steps = steps
        self.counts = dict.fromkeys(steps.channels, 0)
        self.zero = true_zero_counts
        self.camera: Callable[[str, float], float] = lambda joint, true_steps: true_steps
        self.moves: list[dict[int, int]] = []
        self.declared: dict[int, int] | None = None

    # the controller's interface
    @property
    def reported_steps(self) -> dict[int, int]:
        return dict(self.counts)

    async def move_steps(self, targets: dict[int, int], rate_hz: float | None = None) -> None:
        self.moves.append(dict(targets))
        self.counts.update(targets)

    async def declare_position(self, counts: dict[int, int]) -> None:
        self.declared = dict(counts)

    # the observer's interface
    async def measure(
        self, joints: Sequence[str], frames: int, timeout_s: float
    ) -> dict[str, Averaged]:
        out = {}
        for j in joints:
            spec = next(s for s in self.steps.channels.values() if s.joint == j)
            true_steps = self.counts[spec.channel] - self.zero[spec.channel]
            q = spec.sign * self.camera(j, true_steps) * spec.step
            out[j] = Averaged(j, q, 1e-7, 1e-6, frames)
        return out


@pytest.fixture(scope="module")
def steps() -> StepModel:
    return StepModel.from_config(KinematicsConfig(), RobotModel.load())


def _calibrator(robot: FakeRobot) -> Calibrator:
    cfg = ProcedureConfig()
    return Calibrator(robot, robot, robot.steps, cfg, frozenset({"Joint_0"}))  # type: ignore[arg-type]


@pytest.mark.asyncio
async def test_zeros_are_found_to_a_fraction_of_a_step(steps: StepModel) -> None:
    robot = FakeRobot(steps, {0: -12.3, 1: 7.6, 2: -20.2, 3: 3.5})
    result = await _calibrator(robot).run(0.0)
    for c, z in robot.zero.items():
        joint = steps.channels[c].joint
        assert math.isclose(result.zeros[joint].zero_steps, z, abs_tol=1e-6)
    assert robot.declared is not None
    # The declared count plus the kept fraction puts the true zero at joint value zero.
    for c, z in robot.zero.items():
        assert math.isclose(
            robot.counts[c] - z, robot.declared[c] - result.zero_offsets_steps[c], abs_tol=1e-6
        )


@pytest.mark.asyncio
async def test_a_joint_the_camera_does_not_see_move_stops_calibration(steps: StepModel) -> None:
    # The Joint_3_1 tracker on Joint_1_1's disc: its reading stays put whatever it is
    # stepped. Driving on would run the slider into its end stop.
    robot = FakeRobot(steps, {0: 0.0, 1: 0.0, 2: 0.0, 3: -8.0})
    robot.camera = lambda j, s: -26.0 if j == "Joint_3_1" else s
    with pytest.raises(CalibrationError, match="Joint_3_1: stepped \\+26 steps but the camera"):
        await _calibrator(robot).run(0.0)
    assert robot.declared is None
    assert max(m.get(3, 0) for m in robot.moves) == 26  # one approach, then it stopped


@pytest.mark.asyncio
async def test_an_impossible_reading_is_measured_again_never_moved_on(steps: StepModel) -> None:
    robot = FakeRobot(steps, {0: 0.0, 1: 0.0, 2: 0.0, 3: 0.0})
    # Beyond one full travel (100 steps) from anywhere the slider can be.
    robot.camera = lambda j, s: 140.0 if j == "Joint_3_1" else s
    with pytest.raises(CalibrationError, match="Joint_3_1 reads"):
        await _calibrator(robot).run(0.0)
    assert all(3 not in m for m in robot.moves)
