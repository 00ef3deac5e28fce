"""The target-only search evaluates only the candidates near the target, and the compensated
planner keeps settled needles: both must plan exactly as doing all the work would."""

from __future__ import annotations

import numpy as np
import pytest

from needled.kinematics import stepplan
from needled.kinematics.compensate import CompensatedPlanner, unseen_by_settling
from needled.kinematics.ik import ClosedFormIK
from needled.kinematics.model import RobotModel
from needled.kinematics.service import Kinematics
from needled.kinematics.settings import KinematicsConfig
from needled.kinematics.stepplan import StepPlan, StepPlanner
from needled.kinematics.steps import StepModel
from needled.kinematics.targetonly import TargetOnlyPlanner

from .test_compensate import identified  # noqa: F401  (the identified robot's fixture)


def _same(a: StepPlan, b: StepPlan) -> None:
    assert (a.reachable, a.reason, a.steps) == (b.reachable, b.reason, b.steps)
    assert a.joints == b.joints
    assert a.tip_error_mm == b.tip_error_mm or (np.isnan(a.tip_error_mm) and not b.reachable)


def test_a_search_near_the_target_plans_as_the_whole_grid(
    ik: ClosedFormIK, cfg: KinematicsConfig, model: RobotModel, monkeypatch: pytest.MonkeyPatch
) -> None:
    planner = StepPlanner(ik, StepModel.from_config(cfg, model), TargetOnlyPlanner(ik))
    rng = np.random.default_rng(21)
    requests = []
    for k in range(30):
        t = (rng.uniform(-25, 25), rng.uniform(-25, 25), rng.uniform(-70, -20))
        if k % 10 == 9:
            t = (rng.uniform(-90, 90), rng.uniform(-90, 90), rng.uniform(-150, -90))  # outside
        requests.append((t, rng.choice(["least_tilt", "least_motion"])))
    near = [planner.plan_target(t, None, str(rule)) for t, rule in requests]
    with monkeypatch.context() as m:
        m.setattr(stepplan, "_EVALUATED_WHOLE", 10**9)  # every grid evaluated whole
        whole = [planner.plan_target(t, None, str(rule)) for t, rule in requests]
    assert sum(p.reachable for p in near) >= 20
    for a, b in zip(near, whole, strict=True):
        _same(a, b)


def test_the_needle_slides_change_nothing_the_settling_computes(
    identified: Kinematics,  # noqa: F811
) -> None:
    """Settled needles are kept without the slides' values (the tips' directions and the
    guides do not move with them): settling at other slide values gives the same bits."""
    planner = identified.planner
    assert isinstance(planner, CompensatedPlanner) and identified.model is not None
    assert unseen_by_settling(identified.model) == {"Joint_4_1", "Joint_4_2"}
    rng = np.random.default_rng(5)
    for _ in range(10):
        t = (rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-60, -30))
        plan = planner.planner.plan_target(t)
        assert plan.reachable
        slid = {**plan.joints, "Joint_4_1": plan.joints["Joint_4_1"] + rng.uniform(-0.02, 0.02)}
        slid["Joint_4_2"] = plan.joints["Joint_4_2"] + rng.uniform(-0.02, 0.02)
        a, b = planner._settle(plan.joints), planner._settle(slid)
        assert all(a[n] == b[n] for n in planner._free.names)
