"""Closed-form needle-line IK: round trips, branches, special lines, limits, collisions."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from needled.kinematics.ik import ClosedFormIK, IkResult
from needled.kinematics.model import RobotModel
from needled.kinematics.numik import NumericalIK
from needled.kinematics.settings import KinematicsConfig

from .helpers import ACT, random_line


def test_seeded_round_trip_fk_ik_within_1e6_mm(ik: ClosedFormIK) -> None:
    rng = np.random.default_rng(11)
    solved = 0
    for _ in range(400):
        j, entry, target = random_line(ik, rng)
        r = ik.solve_line(target, entry)
        if not r.reachable:
            assert "collides" in r.reason  # the only way an in-limit pose can be refused
            continue
        solved += 1
        assert r.line_error_mm <= 1e-6
        for k in ACT:
            assert r.joints[k] == pytest.approx(j[k], abs=1e-9)
        # Independent FK check of both chains.
        p = ik.model.needle_points_m(ik.model.q_from_joints(r.joints))
        np.testing.assert_allclose(p["needle_tip_1"] * 1e3, target, atol=1e-6)
        np.testing.assert_allclose(p["needle_tip_2"] * 1e3, target, atol=1e-6)
    assert solved > 380


def test_both_joint0_branches_are_used(ik: ClosedFormIK) -> None:
    # Same tilted line, direction reversed in azimuth: needs Joint_0 = az or az - pi.
    a = ik.solve_line((-8.0, -4.0, -30.0), (0.0, 0.0, 0.0))
    b = ik.solve_line((8.0, 4.0, -30.0), (0.0, 0.0, 0.0))
    assert a.reachable and b.reachable
    assert {a.branch, b.branch} == {"A", "B"}
    assert abs(a.joints["Joint_0"] - b.joints["Joint_0"]) < 1e-9  # same plane, opposite tilt
    assert a.joints["Joint_2_1"] == pytest.approx(-b.joints["Joint_2_1"])


def test_least_motion_branch_is_chosen_when_both_fit(ik: ClosedFormIK) -> None:
    # A line in the robot's xz plane: Joint_0 = 0 fits, Joint_0 = pi does not (limits).
    r = ik.solve_line((10.0, 0.0, -30.0), (0.0, 0.0, 0.0), {"Joint_0": 0.2})
    assert r.reachable and abs(r.joints["Joint_0"]) < 1e-12


def test_vertical_line_keeps_current_joint0(ik: ClosedFormIK) -> None:
    r = ik.solve_line((10.0, 5.0, -30.0), (10.0, 5.0, 0.0), {"Joint_0": 0.7})
    assert r.reachable
    assert r.joints["Joint_0"] == pytest.approx(0.7)
    assert r.tilt_rad == 0.0
    assert r.insertion_depth_mm == pytest.approx(30.0)


def test_on_axis_line(ik: ClosedFormIK) -> None:
    # Tilted line through the Joint_0 axis at the skin.
    r = ik.solve_line((6.0, 6.0, -40.0), (0.0, 0.0, 0.0))
    assert r.reachable and r.line_error_mm < 1e-6
    assert r.joints["Joint_0"] == pytest.approx(math.atan2(6, 6) - math.pi * (r.branch == "B"))


def test_target_equal_entry_refused(ik: ClosedFormIK) -> None:
    r = ik.solve_line((1.0, 2.0, -3.0), (1.0, 2.0, -3.0))
    assert not r.reachable and "coincide" in r.reason


def test_target_above_skin_refused_with_amount(ik: ClosedFormIK) -> None:
    r = ik.solve_line((0.0, 0.0, 5.0), (0.0, 0.0, 20.0))
    assert not r.reachable and "above the skin" in r.reason
    assert r.violations[0].excess == pytest.approx(5.0)


@pytest.mark.parametrize(
    ("target", "entry", "name", "excess"),
    [
        ((40.0, 0.0, -10.0), (40.0, 0.0, 0.0), "Joint_1_1", 5.0),  # vertical at x = 40
        ((0.0, 36.25, -10.0), (0.0, 36.25, 0.0), "Joint_3_1", None),  # y beyond the middle
        ((0.0, 0.0, -75.0), (0.0, 0.0, 0.0), "insertion_depth", 5.0),
    ],
)
def test_limit_reasons_name_the_limit_and_amount(
    ik: ClosedFormIK,
    target,
    entry,
    name,
    excess,  # type: ignore[no-untyped-def]
) -> None:
    r = ik.solve_line(target, entry, {"Joint_0": 0.0})
    assert not r.reachable
    names = {v.name: v for v in r.violations}
    assert name in names, r.reason
    if excess is not None:
        assert names[name].excess == pytest.approx(excess, abs=1e-6)
    assert name in r.reason and "by" in r.reason


def test_tilt_beyond_side_translations(ik: ClosedFormIK) -> None:
    # 60 degrees from vertical needs |x1 - x2| = 80 tan 60 = 139 mm > 70 mm.
    t = (30.0 * math.tan(math.radians(60)), 0.0, -30.0)
    r = ik.solve_line(t, (0.0, 0.0, 0.0))
    assert not r.reachable
    assert {v.name for v in r.violations} & {"Joint_1_1", "Joint_1_2", "Joint_2_1"}


def test_needle_length_limit(model: RobotModel) -> None:
    # A deeper insertion allowance makes the 200 mm needle the binding limit.
    ik = ClosedFormIK(model, KinematicsConfig(max_insertion_mm=150.0))
    r = ik.solve_line((0.0, 0.0, -110.0), (0.0, 0.0, 0.0))
    assert not r.reachable
    v = {x.name: x for x in r.violations}
    assert v["needle_length"].excess == pytest.approx(10.0)


def test_collision_with_base_window_is_refused(ik: ClosedFormIK) -> None:
    # Joint_0 near +1.34 rad turns the side travel towards the base's y edge (window ±50 mm).
    j = {"Joint_0": 1.3, "Joint_1_1": -0.035, "Joint_1_2": 0.035, "Joint_3_1": 0.0}
    p = ik.model.needle_points_m(ik.model.q_from_joints(j))
    a, b = p["top_guide"], p["bottom_guide"]
    d = (b - a) / np.linalg.norm(b - a)
    skin = a + d * (a[2] / -d[2])
    t = skin + d * 0.01
    r = ik.solve_line(t * 1e3, skin * 1e3)
    assert not r.reachable and "collides with base_link" in r.reason
    assert "penetration" in r.reason
    assert ik.solve_line(t * 1e3, skin * 1e3, check_collision=False).reachable


def test_numerical_solver_agrees_on_reachable_requests(ik: ClosedFormIK) -> None:
    num = NumericalIK(ik.model, ik.cfg, seed=3)
    rng = np.random.default_rng(5)
    for _ in range(15):
        _, entry, target = random_line(ik, rng)
        a = ik.solve_line(target, entry)
        b = num.solve_line(target, entry)
        assert a.reachable == b.reachable, (a.reason, b.reason)
        if a.reachable:
            for k in ACT:
                assert b.joints[k] == pytest.approx(a.joints[k], abs=1e-6)


def test_no_unreachable_reported_reachable_by_sampling(ik: ClosedFormIK) -> None:
    """Random (entry, target) pairs in a box larger than the workspace: whatever we call
    reachable must pass an independent FK check; whatever we refuse, the numerical solver
    (random restarts) must not solve either."""
    num = NumericalIK(ik.model, ik.cfg, seed=9)
    rng = np.random.default_rng(21)
    refused = 0
    for _ in range(40):
        t = (rng.uniform(-90, 90), rng.uniform(-90, 90), rng.uniform(-90, 0))
        e = (t[0] + rng.uniform(-60, 60), t[1] + rng.uniform(-60, 60), 0.0)
        r = ik.solve_line(t, e)
        if r.reachable:
            q = ik.model.q_from_joints(r.joints)
            for name, info in ik.model.joints.items():
                assert info.lower - 1e-9 <= r.joints[name] <= info.upper + 1e-9
            p = ik.model.needle_points_m(q)
            np.testing.assert_allclose(p["needle_tip_1"] * 1e3, t, atol=1e-6)
        elif refused < 8:
            refused += 1
            assert not num.solve_line(t, e).reachable
    assert refused >= 4


def test_joint0_limit_both_branches(ik: ClosedFormIK) -> None:
    # A line tilted along robot y needs Joint_0 = ±pi/2: both beyond ±1.34 rad.
    r = ik.solve_line((0.0, 10.0, -30.0), (0.0, 0.0, 0.0))
    assert not r.reachable
    v = {x.name: x for x in r.violations}
    assert v["Joint_0"].excess == pytest.approx(math.pi / 2 - 1.34, abs=1e-9)
    assert v["Joint_0"].unit == "rad"


def test_bottom_side_limit_named(ik: ClosedFormIK) -> None:
    # Entry 40 mm out at the skin, target below the axis: the bottom guide is past 35 mm.
    r = ik.solve_line((0.0, 0.0, -10.0), (40.0, 0.0, 0.0), {"Joint_0": 0.0})
    assert not r.reachable
    assert "Joint_1_2" in {x.name for x in r.violations}


def test_the_hot_paths_result_is_the_same_frozen_answer(ik: ClosedFormIK) -> None:
    r = ik.solve_line((8.0, -4.0, -45.0), (5.0, -2.0, 0.0))
    assert r.reachable
    same = IkResult(
        True,
        joints=dict(r.joints),
        insertion_depth_mm=r.insertion_depth_mm,
        tilt_rad=r.tilt_rad,
        branch=r.branch,
        line_error_mm=r.line_error_mm,
    )
    assert r == same and r.reason == "" and r.violations == ()
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.reachable = False  # type: ignore[misc]
