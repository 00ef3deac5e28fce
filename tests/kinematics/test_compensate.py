"""Plans for an identified robot: its joints' origins turned, planned by the design's closed
form with the request corrected, judged by FK of the turned model (not the closed form)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from needled.kinematics import compensate
from needled.kinematics.compensate import CompensatedPlanner
from needled.kinematics.identified import (
    Identification,
    IdentificationFileError,
    OriginFix,
    urdf_sha256,
)
from needled.kinematics.lsq import gauss_newton
from needled.kinematics.model import DEFAULT_URDF, TIP_1
from needled.kinematics.service import Kinematics
from needled.kinematics.settings import KinematicsConfig

# Origin rotations of the size the fit finds on as-built robots (0.1-0.5 degrees).
TURNS_DEG = {
    "Joint_0": (0.1, -0.15, 0.05),
    "Joint_1_1": (-0.45, 0.1, 0.2),
    "Joint_1_2": (0.15, 0.2, -0.35),
    "Joint_3_1": (0.05, 0.0, -0.2),
}
TARGETS = [(x, y, -60.0) for x in (-30.0, 0.0, 25.0) for y in (-10.0, 10.0)]


def _ident() -> Identification:
    return Identification(
        version=1,
        urdf_sha256=urdf_sha256(DEFAULT_URDF),
        markers={},
        pitch={},
        length_reference="test",
        origins={
            j: OriginFix(tuple(np.radians(r)), (1e-4, 1e-4, 1e-4))  # type: ignore[arg-type]
            for j, r in TURNS_DEG.items()
        },
    )


@pytest.fixture(scope="module")
def identified(tmp_path_factory: pytest.TempPathFactory) -> Kinematics:
    path = tmp_path_factory.mktemp("ident") / "identification.json"
    _ident().save(path)
    kin = Kinematics(KinematicsConfig(identification_path=str(path)))
    kin.build()
    return kin


def _line_miss_mm(
    planner: CompensatedPlanner, joints: dict[str, float], target: np.ndarray
) -> float:
    """How far the identified robot's needle, settled in its guides, passes the target."""
    top, bottom = planner.guides_mm(joints)
    axis = (bottom - top) / np.linalg.norm(bottom - top)
    w = target - top
    return float(np.linalg.norm(w - (w @ axis) * axis))


def test_the_file_turns_the_model_and_keeps_the_design(identified: Kinematics) -> None:
    model = identified.model
    assert model is not None and model.design is not model
    assert isinstance(identified.planner, CompensatedPlanner)
    jid = model.model.getJointId("Joint_1_2")
    turned = model.model.jointPlacements[jid].rotation
    given = model.design.model.jointPlacements[jid].rotation
    assert np.allclose(pin.log3(given.T @ turned), np.radians(TURNS_DEG["Joint_1_2"]))
    # The needle's guides move with the turned joints: the same joints, another line.
    q = model.q_from_joints({"Joint_1_2": 0.02, "Joint_1_1": -0.01})
    moved = (
        model.needle_points_m(q)["bottom_guide"] - model.design.needle_points_m(q)["bottom_guide"]
    )
    assert np.linalg.norm(moved) * 1e3 > 0.1


@pytest.mark.parametrize("target", TARGETS)
def test_a_target_only_plan_is_right_on_the_identified_robot(
    identified: Kinematics, target: tuple[float, float, float]
) -> None:
    model, planner = identified.model, identified.planner
    assert model is not None and isinstance(planner, CompensatedPlanner)
    t = np.asarray(target)
    plan = planner.plan_target(target)
    design_plan = planner.planner.plan_target(target)
    assert plan.reachable and design_plan.reachable
    # Judged by FK of the identified model, its needle settled in both guides.
    ours = _line_miss_mm(planner, plan.joints, t)
    theirs = _line_miss_mm(planner, design_plan.joints, t)
    # Ours: within what whole steps allow when the line is held (0.07-0.31 mm seen); the
    # design's plan on this robot: 0.97-1.26 mm.
    assert ours < 0.4
    assert theirs > ours + 0.5
    # What the plan reports is the identified model's: the needle through both guides,
    # pushed from the top guide to where it passes the target (the slide the hand reads).
    assert plan.tip_error_mm == pytest.approx(ours, abs=1e-6)
    pts = {k: v * 1e3 for k, v in model.needle_points_m(model.q_from_joints(plan.joints)).items()}
    axis = pts["bottom_guide"] - pts["top_guide"]
    axis /= np.linalg.norm(axis)
    push_mm = (t - pts["top_guide"]) @ axis
    assert np.linalg.norm(pts[TIP_1] - pts["top_guide"]) == pytest.approx(push_mm, abs=1e-6)
    # The needle, settled through both holes, runs along the top chain's slide: the hand's
    # tip is on the held line. (The bottom chain's slide is turned out of it by a few mrad.)
    assert np.linalg.norm(pts[TIP_1] - (pts["top_guide"] + push_mm * axis)) < 0.05


def test_later_rounds_stay_where_the_rule_chose(identified: Kinematics) -> None:
    """A target-only plan's later rounds correct the request by the model's error at the
    first round's choice, so they must not hop along the redundancy to another near-tie
    (seen searching the whole family: Joint_0 86 steps away), where that error is another.
    Random targets as the planning bench asks: every plan within the window of the design's
    own plan, and on the identified robot within 0.3 mm (whole-step play)."""
    planner = identified.planner
    assert isinstance(planner, CompensatedPlanner)
    ch0 = planner.planner.sm.joint_channels["Joint_0"][0]
    rng = np.random.default_rng(4300)
    errors = []
    for _ in range(20):
        target = (rng.uniform(-25, 25), rng.uniform(-25, 25), rng.uniform(-70, -20))
        plan, design = planner.plan_target(target), planner.planner.plan_target(target)
        assert plan.reachable and design.reachable
        assert abs(plan.steps[ch0] - design.steps[ch0]) <= compensate.NEAR_WINDOW_STEPS + 2
        errors.append(plan.tip_error_mm)
    assert max(errors) < 0.3


def test_the_rules_line_is_held_only_where_the_search_fell_short(
    identified: Kinematics, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The held line (line requests of the design planner) is planned only where the
    # searched rounds missed by more than HOLD_LINE_ABOVE_MM; below, it costs ~3.5 ms for
    # hundredths of a millimetre at best.
    planner = identified.planner
    assert isinstance(planner, CompensatedPlanner)
    lines: list[object] = []
    plan_line = planner.planner.plan_line

    def counted(*args: object, **kw: object) -> object:
        lines.append(args)
        return plan_line(*args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(planner.planner, "plan_line", counted)
    rng = np.random.default_rng(4301)
    held = skipped = 0
    for _ in range(20):
        target = (rng.uniform(-25, 25), rng.uniform(-25, 25), rng.uniform(-70, -20))
        lines.clear()
        plan = planner.plan_target(target)
        assert plan.reachable
        if lines:
            held += 1
        else:
            skipped += 1
            assert plan.tip_error_mm <= compensate.HOLD_LINE_ABOVE_MM
    assert held and skipped


def test_a_line_plan_keeps_both_points_on_the_identified_line(identified: Kinematics) -> None:
    model, planner = identified.model, identified.planner
    assert model is not None and isinstance(planner, CompensatedPlanner)
    target, entry = (10.0, 5.0, -50.0), (14.0, 2.0, 0.0)
    plan = planner.plan_line(target, entry)
    design_plan = planner.planner.plan_line(target, entry)
    assert plan.reachable
    assert _line_miss_mm(planner, plan.joints, np.asarray(entry)) == pytest.approx(
        plan.entry_deviation_mm, abs=1e-6
    )
    assert plan.tip_error_mm < _line_miss_mm(planner, design_plan.joints, np.asarray(target)) - 0.2
    # An unreachable request keeps the design planner's reason.
    far = planner.plan_line((400.0, 0.0, -80.0), (400.0, 0.0, 0.0))
    assert not far.reachable and far.reason


@pytest.mark.parametrize("target", [(400.0, 0.0, -80.0), (0.0, 0.0, -300.0)])
def test_an_unreachable_target_only_request_is_answered_with_the_reason(
    identified: Kinematics, target: tuple[float, float, float]
) -> None:
    # It raised (no plan to search near), and the REST request that asked answered 500.
    planner = identified.planner
    assert isinstance(planner, CompensatedPlanner)
    plan = planner.plan_target(target)
    design = planner.planner.plan_target(target)
    assert not plan.reachable and plan.reason == design.reason != ""


def test_an_implausible_origin_rotation_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "identification.json"
    bad = _ident()
    bad.origins["Joint_0"] = OriginFix((0.2, 0.0, 0.0), (1e-4, 1e-4, 1e-4))
    bad.save(path)
    with pytest.raises(IdentificationFileError, match="origin rotation of Joint_0"):
        Identification.load(path, DEFAULT_URDF)


def test_the_needle_settles_where_the_bounded_solver_would(
    identified: Kinematics, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The settling fit's Gauss-Newton (the fast path) lands where scipy's bounded
    least_squares does, on random joints; where a passive limit binds it hands over."""
    planner = identified.planner
    assert isinstance(planner, CompensatedPlanner)
    rng = np.random.default_rng(11)
    samples = [
        {
            "Joint_0": rng.uniform(-0.3, 0.3),
            "Joint_1_1": rng.uniform(-0.01, 0.01),
            "Joint_1_2": rng.uniform(-0.01, 0.01),
            "Joint_3_1": rng.uniform(-0.005, 0.005),
            "Joint_2_1": 0.0,
            "Joint_2_2": 0.0,
            "Joint_3_2": 0.0,
        }
        for _ in range(15)
    ]
    ours = [planner._settle(j) for j in samples]
    with monkeypatch.context() as m:
        m.setattr(compensate, "gauss_newton", lambda *a: None)  # the bounded solver only
        theirs = [planner._settle(j) for j in samples]
    for a, b in zip(ours, theirs, strict=True):
        for name in planner._free.names:
            assert a[name] == pytest.approx(b[name], abs=1e-9), name
    # A minimum outside the limits: Gauss-Newton declines, the bounded solver decides.
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    assert gauss_newton(lambda x: x - 2.0, np.zeros(2), lo, hi) is None
    inside = gauss_newton(lambda x: x - 0.5, np.zeros(2), lo, hi)
    assert inside is not None and np.allclose(inside, 0.5)
