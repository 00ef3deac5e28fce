"""Joints ↔ steps, coupled and decoupled pairs, and step-aware planning."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from needled.kinematics.ik import ClosedFormIK
from needled.kinematics.model import RobotModel
from needled.kinematics.settings import KinematicsConfig, MotorConfig
from needled.kinematics.stepplan import StepPlanner, _first_by
from needled.kinematics.steps import StepModel
from needled.kinematics.targetonly import TargetOnlyPlanner

from .helpers import random_line


def test_default_channels_and_limits(model: RobotModel, cfg: KinematicsConfig) -> None:
    sm = StepModel.from_config(cfg, model)
    assert sm.channel_limits_steps == {0: (-170, 170), 1: (-56, 56), 2: (-56, 56), 3: (-50, 50)}
    assert sm.channels[1].motors == ("top_side_a", "top_side_b")
    steps = sm.joints_to_steps(
        {"Joint_0": 0.1, "Joint_1_1": 0.010, "Joint_1_2": -0.0031, "Joint_3_1": 0.0}
    )
    assert steps == {0: 13, 1: 16, 2: -5, 3: 0}
    back = sm.steps_to_joints(steps)
    assert back["Joint_1_1"] == pytest.approx(0.010)
    assert back["Joint_0"] == pytest.approx(13 * 2.68 / 340)
    assert (
        sm.joints_to_steps({"Joint_0": 9.0, "Joint_1_1": 1, "Joint_1_2": -1, "Joint_3_1": 0})[0]
        == 170
    )


def test_offset_and_invert(model: RobotModel) -> None:
    cfg = KinematicsConfig(
        motors=[
            MotorConfig(
                name="r",
                channel=0,
                joint="Joint_0",
                step_rad=0.01,
                zero_offset_steps=200,
                invert=True,
            ),
        ]
    )
    sm = StepModel.from_config(cfg, model)
    assert sm.joints_to_steps({"Joint_0": 0.1}) == {0: 190}
    assert sm.steps_to_joints({0: 190})["Joint_0"] == pytest.approx(0.1)
    assert sm.channel_limits_steps[0] == (66, 334)


def test_decoupled_pair_gets_two_channels(model: RobotModel) -> None:
    motors = [m for m in KinematicsConfig().motors if m.name != "top_side_b"]
    motors.append(MotorConfig(name="top_side_b", channel=4, joint="Joint_1_1", step_mm=0.625))
    sm = StepModel.from_config(KinematicsConfig(motors=motors), model)
    assert sm.joint_channels["Joint_1_1"] == (1, 4)
    s = sm.joints_to_steps({"Joint_0": 0, "Joint_1_1": 0.005, "Joint_1_2": 0, "Joint_3_1": 0})
    assert s[1] == s[4] == 8
    assert sm.steps_to_joints({0: 0, 1: 8, 4: 10, 2: 0, 3: 0})["Joint_1_1"] == pytest.approx(
        0.005625
    )


def test_decoupled_pair_with_different_zeros_is_planned_per_motor(
    model: RobotModel, ik: ClosedFormIK
) -> None:
    """After calibration the two motors of a decoupled pair have their own zero counts:
    each must be commanded to the same joint value in its own counts."""
    motors = [m for m in KinematicsConfig().motors if m.name != "top_side_b"]
    motors.append(MotorConfig(name="top_side_b", channel=4, joint="Joint_1_1", step_mm=0.625))
    sm = StepModel.from_config(KinematicsConfig(motors=motors), model).calibrated({1: 0.3, 4: -2.2})
    plan = StepPlanner(ik, sm, TargetOnlyPlanner(ik)).plan_target((10.0, -5.0, -40.0))
    assert plan.reachable
    value = sm.channels[1].to_joint(plan.steps[1])
    assert plan.steps[4] == round(sm.channels[4].to_steps_float(value))
    assert plan.steps[4] != plan.steps[1]  # 2.5 steps apart in their own counts


def test_coupled_motors_must_agree(model: RobotModel) -> None:
    motors = list(KinematicsConfig().motors)
    motors[2] = MotorConfig(name="top_side_b", channel=1, joint="Joint_1_1", step_mm=0.5)
    with pytest.raises(ValueError, match="coupled"):
        StepModel.from_config(KinematicsConfig(motors=motors), model)
    with pytest.raises(ValidationError):
        MotorConfig(name="x", channel=0, joint="Joint_0", step_mm=1.0, step_rad=0.1)
    twice = MotorConfig(name="x", channel=0, joint="Joint_0", step_rad=0.01)
    with pytest.raises(ValidationError, match="duplicate"):
        KinematicsConfig(motors=[twice, twice])
    bad = [MotorConfig(name="x", channel=0, joint="Joint_0", step_mm=1.0)]
    with pytest.raises(ValueError, match="step_rad"):
        StepModel.from_config(KinematicsConfig(motors=bad), model)


@pytest.fixture()
def planner(ik: ClosedFormIK, cfg: KinematicsConfig, model: RobotModel) -> StepPlanner:
    return StepPlanner(ik, StepModel.from_config(cfg, model), TargetOnlyPlanner(ik))


def test_target_only_step_plan_beats_naive_rounding(planner: StepPlanner) -> None:
    rng = np.random.default_rng(8)
    tips, naive = [], []
    for _ in range(40):
        _, _, target = random_line(planner.ik, rng)
        p = planner.plan_target(target)
        assert p.reachable, p.reason
        # Steps are whole and inside the channel limits; FK of the held pose agrees.
        for ch, n in p.steps.items():
            lo, hi = planner.sm.channel_limits_steps[ch]
            assert lo <= n <= hi
        q = planner.ik.model.q_from_joints(p.joints)
        tip = planner.ik.model.needle_points_m(q)["needle_tip_1"] * 1e3
        assert np.linalg.norm(tip - target) == pytest.approx(p.tip_error_mm, abs=1e-6)
        held = planner.sm.steps_to_joints(p.steps)
        for j, v in held.items():
            assert p.joints[j] == pytest.approx(v, abs=1e-12)
        tips.append(p.tip_error_mm)
        naive.append(p.naive_tip_error_mm)
    assert np.percentile(tips, 95) <= 0.05
    assert np.percentile(naive, 95) > 3 * np.percentile(tips, 95)


def test_line_step_plan_reports_entry_deviation(planner: StepPlanner) -> None:
    p = planner.plan_line((10.0, 5.0, -30.0), (2.0, 1.0, 0.0))
    assert p.reachable
    assert p.tip_error_mm <= p.naive_tip_error_mm + 1e-9
    assert 0.0 <= p.entry_deviation_mm < 1.0


def test_target_only_rules(ik: ClosedFormIK) -> None:
    tp = TargetOnlyPlanner(ik)
    r = tp.solve((20.0, 10.0, -40.0), {"Joint_0": 0.3}, "least_tilt")
    assert r.reachable and r.tilt_rad == pytest.approx(0.0, abs=1e-9)
    m = tp.solve((20.0, 10.0, -40.0), {"Joint_0": 0.3}, "least_motion")
    assert m.reachable and abs(m.tilt_rad) > 0.01
    assert (
        ik.motion_cost([m.joints[k] for k in ik_order()], {"Joint_0": 0.3})
        <= ik.motion_cost([r.joints[k] for k in ik_order()], {"Joint_0": 0.3}) + 1e-9
    )
    far = tp.solve((0.0, 0.0, -75.0))
    assert not far.reachable and "insertion_depth" in far.reason
    assert not tp.solve((0.0, 0.0, 3.0)).reachable


def ik_order() -> tuple[str, ...]:
    from needled.kinematics.ik import ORDER

    return ORDER


def test_target_only_finds_collision_free_line_when_optimum_collides(ik: ClosedFormIK) -> None:
    # The most vertical line through this target hits the base window edge.
    target = (7.26606909, -53.76326229, -18.10154315)
    r = TargetOnlyPlanner(ik).solve(target)
    assert r.reachable, r.reason
    q = ik.model.q_from_joints(r.joints)
    data, gdata = ik.model.new_data(), ik.collision.new_data()
    assert ik.collision.check_q(q, data, gdata) is None


def test_calibrated_zero_is_fractional_and_limits_stay_inside_the_urdf(model: RobotModel) -> None:
    sm = StepModel.from_config(KinematicsConfig(), model)
    cal = sm.calibrated({1: 0.37, 0: -12.4})
    spec = cal.channels[1]
    assert spec.zero_offset_steps == 0.37
    # joint = (steps - zero) * step: 0.37 steps of 0.625 mm
    assert (
        abs(cal.steps_to_joints({0: -12.4, 1: 0, 2: 0, 3: 0})["Joint_1_1"] + 0.37 * 0.625e-3)
        < 1e-12
    )
    for c, (lo, hi) in cal.channel_limits_steps.items():
        s = cal.channels[c]
        for n in (lo, hi):
            q = s.to_joint(n)
            assert s.joint_lower - 1e-12 <= q <= s.joint_upper + 1e-12
        # one step further would leave the URDF window
        assert not (s.joint_lower <= s.to_joint(hi + 1) <= s.joint_upper)
    assert cal.channels[2] == sm.channels[2]  # untouched channels unchanged
    with pytest.raises(ValueError, match="not finite"):
        sm.calibrated({1: float("nan")})
    with pytest.raises(KeyError):
        sm.calibrated({9: 0.0})


@pytest.mark.parametrize("rule", ["least_motion", "least_tilt"])
def test_the_refined_platform_angle_is_as_good_as_a_bounded_scalar_search(
    ik: ClosedFormIK, rule: str
) -> None:
    """The grid zoom that replaced scipy's bounded Brent search (one vectorised cost per
    level instead of ~25 one-point calls) finds a cost no worse than Brent's, on random
    targets, from a current pose that makes the cost kinked (least motion)."""
    from scipy.optimize import minimize_scalar

    tp = TargetOnlyPlanner(ik)
    rng = np.random.default_rng(3)
    current = {"Joint_0": 0.2, "Joint_1_1": 0.004, "Joint_1_2": -0.006}
    psi = tp.psi_grid
    step = float(psi[1] - psi[0])
    compared = 0
    for _ in range(30):
        t = (rng.uniform(-0.035, 0.03), rng.uniform(-0.015, 0.015), rng.uniform(-0.07, -0.02))
        _, cost = tp._costs(t, psi, current, rule)
        if cost is None or not np.isfinite(cost).any():
            continue
        k = int(np.argmin(cost))
        p0, lo, hi = float(psi[k]), float(psi.min()), float(psi.max())

        def f(p: float, t: tuple[float, float, float] = t) -> float:
            _, c = tp._costs(t, np.array([p]), current, rule)
            return float(min(c[0], 1e9)) if c is not None else 1e9

        brent = minimize_scalar(
            f,
            bounds=(max(lo, p0 - step), min(hi, p0 + step)),
            method="bounded",
            options={"xatol": 1e-10},
        )
        p, c = tp._refine(t, p0, float(cost[k]), step, lo, hi, current, rule)
        assert abs(p - p0) <= step + 1e-12
        assert c <= min(float(brent.fun), float(cost[k])) + 1e-9, (t, p, brent.x)
        assert c == pytest.approx(f(p), abs=1e-12)  # the cost it says is the cost there
        compared += 1
    assert compared >= 20


def test_the_first_of_a_stable_sort_without_sorting_the_rest() -> None:
    rng = np.random.default_rng(8)
    for _ in range(200):
        # Many exact ties, as tip errors of mirrored step combinations have.
        key = rng.integers(0, int(rng.integers(1, 30)), size=int(rng.integers(0, 300))) * 0.5
        count = int(rng.integers(0, 40))
        want = np.argsort(key, kind="stable")[:count]
        assert np.array_equal(_first_by(key, count), want)


def test_a_grid_is_evaluated_as_its_candidates_spelled_out(planner: StepPlanner) -> None:
    """Evaluated on broadcast axes, each candidate's error, limits and joints are those of
    the same candidate evaluated alone in a flat list."""
    rng = np.random.default_rng(9)
    t = (0.004, -0.003, -0.05)
    axes = [
        np.arange(-20, 21, 5, dtype=float)[:, None, None, None],
        rng.integers(-80, 81, size=(9, 1, 15, 2)).astype(float),  # beyond its limits too
        np.arange(-56, 57, 8, dtype=float)[None, None, :, None],
        np.array([-3.0, 4.0])[None, :, None, None],
    ]
    shape = np.broadcast_shapes(*(a.shape for a in axes))
    err, ok, q, depth, _ = planner._evaluate(axes, t)
    flat = [np.broadcast_to(a, shape).ravel() for a in axes]
    err1, ok1, q1, depth1, _ = planner._evaluate(flat, t)
    assert np.array_equal(np.broadcast_to(err, shape).ravel(), err1)
    assert np.array_equal(np.broadcast_to(ok, shape).ravel(), ok1)
    assert ok1.any() and not ok1.all()  # the grid straddles the limits
    assert np.array_equal(np.broadcast_to(depth, shape).ravel(), depth1)
    for name, v in q.items():
        assert np.array_equal(np.broadcast_to(v, shape).ravel(), q1[name]), name


def test_a_request_near_a_plan_is_planned_near_it(planner: StepPlanner) -> None:
    """A compensated planner's later rounds: a request moved by a millimetre or two is
    searched within the window of the plan it moved from, and planned as exactly there."""
    rng = np.random.default_rng(12)
    ch0, ch2 = planner.sm.joint_channels["Joint_0"][0], planner.sm.joint_channels["Joint_1_2"][0]
    for _ in range(15):
        _, _, target = random_line(planner.ik, rng, depth_frac=0.5)
        first = planner.plan_target(target)
        assert first.reachable, first.reason
        moved = tuple(np.asarray(target) + rng.uniform(-1.5, 1.5, 3))
        near = planner.plan_target_near(moved, first, 10)
        assert near.reachable, near.reason
        assert abs(near.steps[ch0] - first.steps[ch0]) <= 10
        assert abs(near.steps[ch2] - first.steps[ch2]) <= 10
        q = planner.ik.model.q_from_joints(near.joints)
        tip = planner.ik.model.needle_points_m(q)["needle_tip_1"] * 1e3
        assert np.linalg.norm(tip - np.asarray(moved)) == pytest.approx(near.tip_error_mm, abs=1e-6)
        assert near.tip_error_mm <= 0.1
        assert near.continuous is first.continuous  # not solved again


def test_a_request_with_nothing_near_is_searched_whole(planner: StepPlanner) -> None:
    first = planner.plan_target((20.0, 10.0, -50.0))
    far = (-25.0, -25.0, -45.0)  # no whole step at first's Joint_0 and bottom counts reaches it
    whole = planner.plan_target(far, first.joints, "least_motion")
    got = planner.plan_target_near(far, first, 0)
    assert whole.reachable and got.steps == whole.steps
    with pytest.raises(ValueError):
        planner.plan_target_near(far, planner.plan_target((0.0, 0.0, 5.0)), 10)
