"""Calibration logic against a fake robot: what it moves, and when it refuses to go on."""

from __future__ import annotations

import math

import pytest

from needled.kinematics.steps import StepModel
from needled.procedure.calibrate import CalibrationError, Calibrator
from needled.procedure.settings import ProcedureConfig

from .fakes import FakeRobot


def _calibrator(robot: FakeRobot) -> Calibrator:
    cfg = ProcedureConfig()
    return Calibrator(robot, robot, robot.steps, cfg, frozenset({"Joint_0"}))  # type: ignore[arg-type]


@pytest.mark.asyncio
async def test_zeros_are_found_to_a_fraction_of_a_step(steps: StepModel) -> None:
    zero_counts = {0: -12.3, 1: 7.6, 2: -20.2, 3: 3.5}  # in the counts from power-up
    robot = FakeRobot(steps, {c: -z for c, z in zero_counts.items()})
    result = await _calibrator(robot).run(0.0)
    for c, z in zero_counts.items():
        joint = steps.channels[c].joint
        assert math.isclose(result.zeros[joint].zero_steps, z, abs_tol=1e-6)
    assert len(robot.declared) == 1
    # Every zero is read only from frames the model knows to 2 steps (the one-frame looks
    # for a marker in view are not readings).
    measures = [e for e in robot.log if e[0] == "measure"]
    bounds = [(e[1], b) for e, b in zip(measures, robot.max_sigma, strict=True) if e[2] > 1]
    assert bounds and all(b == {j: 2.0 * steps.step_size(j) for j in js} for js, b in bounds)
    # The declared count less the kept fraction is where the motor truly is.
    for c in zero_counts:
        assert math.isclose(
            robot.true[c], robot.declared[0][c] - result.zero_offsets_steps[c], abs_tol=1e-6
        )


@pytest.mark.asyncio
async def test_a_joint_the_camera_does_not_see_move_stops_calibration(steps: StepModel) -> None:
    # The Joint_3_1 tracker on Joint_1_1's disc: its reading stays put whatever it is
    # stepped. Driving on would run the slider into its end stop.
    robot = FakeRobot(steps, {3: 8.0})
    robot.camera = lambda j, s: -26.0 if j == "Joint_3_1" else s
    with pytest.raises(CalibrationError, match="Joint_3_1: stepped \\+26 steps but the camera"):
        await _calibrator(robot).run(0.0)
    assert robot.declared == []
    # One approach (on squaring's leg back), then it stopped.
    assert [m[3] for m in robot.moves if 3 in m] == [26]


@pytest.mark.asyncio
async def test_an_impossible_reading_is_measured_again_never_moved_on(steps: StepModel) -> None:
    robot = FakeRobot(steps, {})
    # Beyond one full travel (100 steps) from anywhere the slider can be.
    robot.camera = lambda j, s: 140.0 if j == "Joint_3_1" else s
    with pytest.raises(CalibrationError, match="Joint_3_1 reads"):
        await _calibrator(robot).run(0.0)
    assert all(3 not in m for m in robot.moves)


@pytest.mark.asyncio
async def test_coupled_pairs_are_driven_into_the_nearer_end_stop_and_back(
    steps: StepModel,
) -> None:
    # Channel 1 powered up 20 steps above its zero (nearer its upper end), channel 2 30
    # below (nearer its lower end); the others are single motors and are not squared.
    robot = FakeRobot(steps, {1: 20.0, 2: -30.0})
    cfg = ProcedureConfig()
    await Calibrator(robot, robot, robot.steps, cfg, frozenset({"Joint_0"})).run(0.0)  # type: ignore[arg-type]
    over = cfg.square_overdrive_steps
    hi1 = steps.channel_limits_steps[1][1]
    lo2 = steps.channel_limits_steps[2][0]
    # First move: both pairs at once, each past its nearer end by the overdrive (from the
    # camera's reading: the MCU counts from 0 at power-up); then back by that end's travel,
    # to the overdrive from the zero here (no stop holds the fake's motors): the pairs'
    # approaches are that leg, not a trip of their own from where they powered up.
    # The single motors, at their zeros already, go a step out and back with them.
    assert robot.moves[0] == {1: hi1 - 20 + over, 2: lo2 + 30 - over, 0: 1, 3: 1}
    assert robot.moves[1] == {1: -20 + over, 2: 30 - over, 0: 0, 3: 0}
    # The rotation's group (at its zero already: its verify move out and back), then each
    # pair's approach is the overdrive only.
    assert robot.moves[2:5] == [{0: 4}, {0: 0}, {1: -20}]
    assert robot.moves[7] == {2: 30}
    assert robot.released == 1  # the travel limits released first: the stops lie beyond
    # Off, every joint in one group: the first move is the coarse approach of every joint
    # off its zero, all at once.
    robot = FakeRobot(steps, {1: 20.0, 2: -30.0, 0: 5.0})
    every = [["Joint_0", "Joint_1_1", "Joint_3_1", "Joint_1_2"]]
    off = cfg.model_copy(update={"square_overdrive_steps": 0, "calibration_order": every})
    result = await Calibrator(robot, robot, robot.steps, off, frozenset({"Joint_0"})).run(0.0)  # type: ignore[arg-type]
    assert set(robot.moves[0]) == {0, 1, 2} and robot.released == 0
    # The least time that travel allows: the longest channel (30 steps to its zero, then the
    # verify move out and back) at the move rate.
    assert result.travel_bound_s == pytest.approx((30 + 2 * off.verify_offset_steps) / 8.0)
    # Groups in turn, as the thesis zeroed (the default): the rotation first, alone.
    robot = FakeRobot(steps, {1: 20.0, 2: -30.0, 0: 5.0})
    thesis = off.model_copy(update={"calibration_order": ProcedureConfig().calibration_order})
    assert thesis.calibration_order == [["Joint_0"], ["Joint_1_1", "Joint_3_1"], ["Joint_1_2"]]
    await Calibrator(robot, robot, robot.steps, thesis, frozenset({"Joint_0"})).run(0.0)  # type: ignore[arg-type]
    assert set(robot.moves[0]) == {0}


@pytest.mark.asyncio
async def test_the_single_motors_approach_on_the_pairs_leg_back(steps: StepModel) -> None:
    # Rotation 12 steps off its zero, the middle slider 4: both move on the one leg back
    # from the end stops, so their groups begin with the verification, not an approach.
    robot = FakeRobot(steps, {0: 12.3, 1: 20.0, 2: -30.0, 3: -4.4})
    result = await _calibrator(robot).run(0.0)
    assert robot.moves[1][0] == -12 and robot.moves[1][3] == 4
    assert set(robot.moves[0]) == {1, 2}  # the stops' leg: the pairs only
    k = ProcedureConfig().verify_offset_steps
    assert robot.moves[2:4] == [{0: -12 + k}, {0: -12}]  # Joint_0's group: verify only
    assert math.isclose(result.zeros["Joint_0"].zero_steps, -12.3, abs_tol=1e-6)
    assert math.isclose(result.zeros["Joint_3_1"].zero_steps, 4.4, abs_tol=1e-6)


@pytest.mark.asyncio
async def test_a_motor_two_phases_off_takes_its_wrong_step_before_it_is_read(
    steps: StepModel,
) -> None:
    # Both single motors sit at their zeros, powered up two phases off their valves: the
    # first step of each goes the other way. Their step out and back on the squaring legs
    # takes it, so each group's verification agrees at once (before, the landing reading
    # was taken before that step: 2 steps off the next two, and the group started over).
    robot = FakeRobot(steps, {1: 20.0, 2: -30.0})
    robot.wrong_first_step = {0, 3}
    result = await _calibrator(robot).run(0.0)
    k = ProcedureConfig().verify_offset_steps
    # The motors ended 2 steps below their counts: each approaches 2 steps and is verified
    # once, out and back (no second attempt, the other way).
    assert [m for m in robot.moves[2:] if 0 in m] == [{0: 2}, {0: 2 + k}, {0: 2}]
    assert [m[3] for m in robot.moves[2:] if 3 in m] == [2, 2 + k, 2]
    for joint in ("Joint_0", "Joint_3_1"):
        assert math.isclose(result.zeros[joint].zero_steps, 2.0, abs_tol=1e-6)


@pytest.mark.asyncio
async def test_a_pose_that_misreads_is_verified_the_other_way(steps: StepModel) -> None:
    # Joint_1_2's marker reads 1.4 steps off only beyond +3 steps (partly hidden there):
    # the verification out to +4 fails, the next attempt goes out to -4 and agrees.
    robot = FakeRobot(steps, {2: 0.3})
    robot.camera = lambda j, s: s + 1.4 if j == "Joint_1_2" and s > 3.0 else s
    result = await _calibrator(robot).run(0.0)
    assert math.isclose(result.zeros["Joint_1_2"].zero_steps, -0.3, abs_tol=1e-6)
    assert any(m.get(2, 0) < 0 for m in robot.moves)  # it went the other way
    # A wrong step size spoils both ways: refused, whichever way it goes out.
    robot = FakeRobot(steps, {2: 0.3})
    robot.camera = lambda j, s: s * 1.3 if j == "Joint_1_2" else s
    with pytest.raises(CalibrationError, match="Joint_1_2: zero estimates"):
        await _calibrator(robot).run(0.0)
    assert robot.declared == []


@pytest.mark.asyncio
async def test_a_landed_approach_is_read_once_and_that_reading_is_the_first_round(
    steps: StepModel,
) -> None:
    # Joint_0 powered up 9 steps off: a coarse reading, the approach, then one fine reading
    # of the landing, the verify move out, a fine reading, back, a fine reading. No pose is
    # read twice with nothing moved between (each reading is a camera's 0.6-1.4 s).
    robot = FakeRobot(steps, {0: 9.0})
    cfg = ProcedureConfig().model_copy(update={"square_overdrive_steps": 0})
    await Calibrator(robot, robot, robot.steps, cfg, frozenset({"Joint_0"})).run(0.0)  # type: ignore[arg-type]
    rotation = [e for e in robot.log if (e[0] == "move" and 0 in e[1]) or e[1:2] == (("Joint_0",),)]
    k = cfg.verify_offset_steps
    assert rotation == [
        ("measure", ("Joint_0",), cfg.coarse_frames),
        ("move", {0: -9}),
        ("measure", ("Joint_0",), cfg.fine_frames),
        ("move", {0: -9 + k}),
        ("measure", ("Joint_0",), cfg.fine_frames),
        ("move", {0: -9}),
        ("measure", ("Joint_0",), cfg.fine_frames),
    ]
    # A joint already within reach is read coarsely, then finely: the coarse reading's
    # 6 frames are too few for a zero.
    robot = FakeRobot(steps, {0: 0.4})
    await Calibrator(robot, robot, robot.steps, cfg, frozenset({"Joint_0"})).run(0.0)  # type: ignore[arg-type]
    assert [e[2] for e in robot.log if e[0] == "measure" and e[1] == ("Joint_0",)][:2] == [
        cfg.coarse_frames,
        cfg.fine_frames,
    ]


@pytest.mark.asyncio
@pytest.mark.parametrize(("frame_sigma_steps", "fine_taken"), [(0.16, 11), (0.05, 5), (0.3, 15)])
async def test_a_fine_zero_reading_ends_once_it_is_precise_enough(
    steps: StepModel, frame_sigma_steps: float, fine_taken: int
) -> None:
    # The standard error after n frames is sigma / sqrt(n): within zero_precision_steps
    # (0.05) from n = 11 at 0.16 steps a frame; at once (the minimum, 5) at 0.05; never
    # within 15 frames at 0.3, which then takes all 15. Coarse readings take theirs.
    robot = FakeRobot(steps, {0: 9.0})
    robot.frame_sigma_steps = frame_sigma_steps
    cfg = ProcedureConfig().model_copy(update={"square_overdrive_steps": 0})
    assert (cfg.zero_precision_steps, cfg.fine_min_frames) == (0.05, 5)
    await Calibrator(robot, robot, robot.steps, cfg, frozenset({"Joint_0"})).run(0.0)  # type: ignore[arg-type]
    asked = [e[2] for e in robot.log if e[0] == "measure"]
    # The first: one frame that every joint is in view.
    assert asked[0] == robot.taken[0] == 1
    asked, taken = asked[1:], robot.taken[1:]
    assert asked[0] == cfg.coarse_frames and taken[0] == cfg.coarse_frames
    fine = [n for a, n in zip(asked, taken, strict=True) if a == cfg.fine_frames]
    assert fine and set(fine) == {fine_taken}


@pytest.mark.asyncio
async def test_a_joint_hidden_where_calibration_begins_is_stepped_into_view(
    steps: StepModel,
) -> None:
    # A cable across Joint_1_1's disc from 8 to 30 steps above its zero; the robot holds
    # at 12 (a STOP there), count -2 since power-up. Towards count 0 (+16: 28 above zero)
    # is still under it; 16 the other way (-4) is clear: calibration goes on from there.
    robot = FakeRobot(steps, {1: 12.0, 3: -4.0})
    robot.counts[1] = -2
    robot.hidden = lambda j, s: j == "Joint_1_1" and 8.0 <= s <= 30.0
    stages: list[str] = []
    cfg = ProcedureConfig()
    calib = Calibrator(robot, robot, robot.steps, cfg, frozenset({"Joint_0"}), stages.append)  # type: ignore[arg-type]
    result = await calib.run(0.0)
    step = cfg.find_marker_step_steps
    assert robot.moves[:2] == [{1: -2 + step}, {1: -2 - step}]  # only the hidden joint
    assert stages[0] == "looking for Joint_1_1: the camera does not read it here"
    assert math.isclose(result.zeros["Joint_1_1"].zero_steps, -14.0, abs_tol=1e-6)
    assert math.isclose(result.zeros["Joint_3_1"].zero_steps, 4.0, abs_tol=1e-6)
    assert len(robot.declared) == 1


@pytest.mark.asyncio
async def test_a_marker_hidden_everywhere_it_looks_stops_calibration_where_it_began(
    steps: StepModel,
) -> None:
    robot = FakeRobot(steps, {1: 1.0})
    robot.hidden = lambda j, s: j == "Joint_3_1"
    cfg = ProcedureConfig()
    with pytest.raises(CalibrationError, match="did not read Joint_3_1 here nor up to 32 steps"):
        await _calibrator(robot).run(0.0)
    # Out 16 and 32 each way (towards count 0 first: +, as the count is 0), then back.
    reach = [m[3] for m in robot.moves]
    step = cfg.find_marker_step_steps
    assert reach == [step, -step, 2 * step, -2 * step, 0]
    assert all(set(m) == {3} for m in robot.moves)  # nothing else moved
    assert robot.declared == []


@pytest.mark.asyncio
async def test_a_camera_that_reads_no_joint_moves_nothing(steps: StepModel) -> None:
    # Covered, or looking elsewhere: stepping the robot about would find nothing.
    robot = FakeRobot(steps, {1: 1.0})
    robot.hidden = lambda j, s: True
    with pytest.raises(CalibrationError, match="nothing moved"):
        await _calibrator(robot).run(0.0)
    assert robot.moves == [] and robot.declared == []
