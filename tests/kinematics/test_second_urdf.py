"""A second URDF with other dimensions changes the solver's answers (nothing hard-coded)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from needled.kinematics.ik import ClosedFormIK
from needled.kinematics.model import DEFAULT_URDF, RobotModel
from needled.kinematics.settings import KinematicsConfig

from .helpers import ACT, random_line

SCALE = 1.25


def _scaled_urdf(tmp: Path) -> Path:
    """Every length ×1.25 (origins, primitive sizes, prismatic limits); Joint_0 offset
    along x by 7 mm so the rotation axis no longer passes through the robot origin."""
    text = DEFAULT_URDF.read_text()

    def nums(m: re.Match[str]) -> str:
        vals = " ".join(f"{float(v) * SCALE:.9g}" for v in m.group(2).split())
        return f'{m.group(1)}="{vals}"'

    text = re.sub(r'(xyz|size|radius|length)="([^"]+)"', nums, text)
    for j in ("Joint_1_1", "Joint_1_2", "Joint_3_1", "Joint_3_2", "Joint_4_1", "Joint_4_2"):
        block = re.search(rf'<joint name="{j}".*?</joint>', text, re.S)
        assert block
        new = re.sub(
            r'(lower|upper)="([^"]+)"',
            lambda m: f'{m.group(1)}="{float(m.group(2)) * SCALE:.9g}"',
            block.group(0),
        )
        text = text.replace(block.group(0), new)
    # Axis directions were scaled too; restore unit axes.
    text = re.sub(
        r'<axis xyz="([^"]+)"/>',
        lambda m: (
            '<axis xyz="' + " ".join(f"{float(v) / SCALE:.9g}" for v in m.group(1).split()) + '"/>'
        ),
        text,
    )
    j0 = re.search(r'<joint name="Joint_0".*?</joint>', text, re.S)
    assert j0
    text = text.replace(
        j0.group(0), j0.group(0).replace('<origin xyz="0 0 0"/>', '<origin xyz="0.007 0 0"/>')
    )
    path = tmp / "scaled.urdf"
    path.write_text(text)
    return path


def test_constants_follow_the_urdf(tmp_path: Path) -> None:
    ik = ClosedFormIK(RobotModel.load(_scaled_urdf(tmp_path)), KinematicsConfig())
    g = ik.geo
    assert g.top_height_m == pytest.approx(0.125)
    assert g.bot_height_m == pytest.approx(0.025)
    assert g.needle_length_m == pytest.approx(0.25)
    assert g.centre_xy_m[0] == pytest.approx(0.007)
    assert g.upper["Joint_1_1"] == pytest.approx(0.035 * SCALE)


def test_same_request_different_answer_and_round_trip(tmp_path: Path, ik: ClosedFormIK) -> None:
    other = ClosedFormIK(RobotModel.load(_scaled_urdf(tmp_path)), KinematicsConfig())
    req = ((12.0, 4.0, -35.0), (2.0, 1.0, 0.0))
    a, b = ik.solve_line(*req), other.solve_line(*req)
    assert a.reachable and b.reachable
    assert abs(a.joints["Joint_1_1"] - b.joints["Joint_1_1"]) > 1e-3
    p = other.model.needle_points_m(other.model.q_from_joints(b.joints))
    np.testing.assert_allclose(p["needle_tip_1"] * 1e3, req[0], atol=1e-6)
    rng = np.random.default_rng(2)
    for _ in range(100):
        j, entry, target = random_line(other, rng)
        r = other.solve_line(target, entry)
        if r.reachable:
            assert r.line_error_mm <= 1e-6
            for k in ACT:
                assert r.joints[k] == pytest.approx(j[k], abs=1e-9)


def test_passive_tilt_limit_from_urdf_is_enforced(tmp_path: Path) -> None:
    text = DEFAULT_URDF.read_text()
    block = re.search(r'<joint name="Joint_2_1".*?</joint>', text, re.S)
    assert block
    tight = block.group(0).replace('lower="-0.75" upper="0.75"', 'lower="-0.2" upper="0.2"')
    path = tmp_path / "tight.urdf"
    path.write_text(text.replace(block.group(0), tight))
    ik = ClosedFormIK(RobotModel.load(path), KinematicsConfig())
    req = ((10.0, 0.0, -30.0), (0.0, 0.0, 0.0))  # tilt atan(10/30) = 0.32 rad
    r = ik.solve_line(*req)
    assert not r.reachable
    v = {x.name: x for x in r.violations}
    assert v["Joint_2_1"].excess == pytest.approx(abs(np.arctan(1 / 3)) - 0.2, abs=1e-9)
    nominal = ClosedFormIK(RobotModel.load(), KinematicsConfig())
    assert nominal.solve_line(*req).reachable


def _skewed_urdf(tmp: Path) -> Path:
    """Top side rail inclined 3° (Joint_1_1 axis not horizontal): outside the closed form."""
    text = DEFAULT_URDF.read_text()
    block = re.search(r'<joint name="Joint_1_1".*?</joint>', text, re.S)
    assert block
    path = tmp / "skewed.urdf"
    path.write_text(
        text.replace(block.group(0), block.group(0).replace('xyz="1 0 0"', 'xyz="0.9986 0 0.0523"'))
    )
    return path


def test_numerical_solver_is_the_fallback_outside_the_closed_form(tmp_path: Path) -> None:
    import asyncio

    from needled.kinematics.geometry import UnsupportedGeometry, derive_geometry
    from needled.kinematics.numik import NumericalIK
    from needled.kinematics.service import Kinematics

    path = _skewed_urdf(tmp_path)
    model = RobotModel.load(path)
    with pytest.raises(UnsupportedGeometry, match="Joint_1_1"):
        derive_geometry(model)
    num = NumericalIK(model, KinematicsConfig(), seed=4)
    for target, entry in (
        ((0.0, 0.0, -30.0), (0.0, 0.0, 0.0)),
        ((4.0, 1.0, -30.0), (0.0, 0.0, 0.0)),
    ):
        r = num.solve_line(target, entry)
        assert r.reachable, r.reason
        p = model.needle_points_m(model.q_from_joints(r.joints))
        np.testing.assert_allclose(p["needle_tip_1"] * 1e3, target, atol=1e-6)
        np.testing.assert_allclose(p["needle_tip_2"] * 1e3, target, atol=1e-6)

    async def service() -> None:
        k = Kinematics(KinematicsConfig(urdf_path=str(path)))
        await k.start()
        try:
            with pytest.raises(RuntimeError, match="no closed form"):
                await k.plan_target((0.0, 0.0, -30.0))
            assert (await k.solve_line_numeric((4.0, 1.0, -30.0), (0.0, 0.0, 0.0))).reachable
        finally:
            await k.stop()

    asyncio.run(service())


@pytest.mark.parametrize(
    ("joint", "old", "new", "target", "excess_mm"),
    [
        (
            "Joint_3_2",
            'lower="-0.035" upper="0.035"',
            'lower="-0.005" upper="0.005"',
            (0.0, 10.0, -20.0),
            5.0,
        ),
        (
            "Joint_4_2",
            'lower="-0.020" upper="0.160"',
            'lower="-0.020" upper="0.030"',
            (0.0, 0.0, -40.0),
            10.0,
        ),
    ],
)
def test_passive_slider_limits_from_urdf(  # type: ignore[no-untyped-def]
    tmp_path: Path, joint, old, new, target, excess_mm
) -> None:
    text = DEFAULT_URDF.read_text()
    block = re.search(rf'<joint name="{joint}".*?</joint>', text, re.S)
    assert block and old in block.group(0)
    path = tmp_path / "tight.urdf"
    path.write_text(text.replace(block.group(0), block.group(0).replace(old, new)))
    ik = ClosedFormIK(RobotModel.load(path), KinematicsConfig())
    entry = (target[0], target[1], 0.0)  # vertical line
    r = ik.solve_line(target, entry)
    assert not r.reachable
    v = {x.name: x for x in r.violations}
    assert v[joint].excess == pytest.approx(excess_mm, abs=1e-9)
