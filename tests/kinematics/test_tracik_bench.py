"""The TRAC-IK row of ``needled bench ik``: our FK check judges both solvers alike."""

from __future__ import annotations

import importlib
import json
from typing import Any

import pytest

from needled.bench import ik as bench_ik
from needled.bench import tracik
from needled.kinematics.ik import ClosedFormIK
from needled.kinematics.model import RobotModel
from needled.kinematics.settings import KinematicsConfig


@pytest.fixture(scope="module")
def setup() -> tuple[ClosedFormIK, list[Any], list[tracik.PoseRequest]]:
    model = RobotModel.load()
    ik = ClosedFormIK(model, KinematicsConfig())
    drawn = bench_ik.drawn_requests(ik, 30, seed=5)
    reqs = tracik.pose_requests(model, [q for *_, q in drawn], [(e, t) for e, t, _ in drawn])
    return ik, drawn, reqs


def test_check_accepts_the_drawn_joints_and_refuses_a_shifted_or_out_of_limit_one(
    setup: tuple[ClosedFormIK, list[Any], list[tracik.PoseRequest]],
) -> None:
    ik, drawn, reqs = setup
    tol = tracik.SUCCESS_TOLERANCE_MM
    for (_, _, q), r in zip(drawn, reqs, strict=True):
        joints = ik.model.joints_from_q(q)
        assert tracik.check_solution(ik.model, joints, r, tol) == ""
        shifted = {**joints, "Joint_1_1": joints["Joint_1_1"] + 0.2e-3}  # 0.2 mm off
        assert tracik.check_solution(ik.model, shifted, r, tol).startswith("FK misses the line")
    joints = ik.model.joints_from_q(drawn[0][2])
    beyond = {**joints, "Joint_0": ik.model.joints["Joint_0"].upper + 0.01}
    assert "Joint_0 outside its limits" in tracik.check_solution(ik.model, beyond, reqs[0], tol)
    assert "outside its limits" in tracik.check_solution(
        ik.model, {**joints, "Joint_3_1": float("nan")}, reqs[0], tol
    )


def test_trac_ik_solves_both_chains_and_our_check_agrees(
    setup: tuple[ClosedFormIK, list[Any], list[tracik.PoseRequest]],
) -> None:
    ik, _, reqs = setup
    rows = tracik.trac_ik_rows(ik.model, reqs)
    assert "missing" not in rows, rows.get("missing")  # a dev dependency: it must import
    for kind in tracik.SOLVE_TYPES:
        row = rows[kind]
        assert row["success_rate"] >= 0.9, row
        assert row["converged_rate"] >= row["success_rate"]
        assert sum(row["failures"].values()) == round((1 - row["success_rate"]) * len(reqs))
        assert 0 < row["median_us"] <= row["p99_us"]


def test_missing_pytracik_is_reported_not_faked(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    real = importlib.import_module

    def no_tracik(name: str, *args: Any) -> Any:
        if name == "pytracik":
            raise ImportError("No module named 'pytracik'")
        return real(name, *args)

    monkeypatch.setattr(tracik.importlib, "import_module", no_tracik)
    rc = bench_ik.main(
        [
            "--requests",
            "20",
            "--step-requests",
            "2",
            "--cross-check",
            "2",
            "--baseline-requests",
            "5",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["trac_ik"] == {"missing": "pytracik not importable: No module named 'pytracik'"}
    assert out["speedup_vs_trac_ik"] is None
