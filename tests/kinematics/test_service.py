"""The daemon-facing kinematics component: lifecycle and off-loop planning."""

from __future__ import annotations

from pathlib import Path

import pytest

from needled.kinematics.model import resolve_urdf
from needled.kinematics.service import Kinematics
from needled.kinematics.settings import KinematicsConfig


@pytest.mark.asyncio
async def test_component_plans_off_the_loop() -> None:
    k = Kinematics(KinematicsConfig())
    assert k.model is None  # no I/O before start()
    with pytest.raises(RuntimeError):
        await k.plan_target((0.0, 0.0, -30.0))
    await k.start()
    try:
        p = await k.plan_target((10.0, 5.0, -30.0))
        assert p.reachable and p.tip_error_mm < 0.1
        line = await k.plan_line((5.0, 2.0, -30.0), (0.0, 0.0, 0.0))
        assert line.reachable and set(line.steps) == {0, 1, 2, 3}
        num = await k.solve_line_numeric((5.0, 2.0, -30.0), (0.0, 0.0, 0.0))
        assert num.reachable
    finally:
        await k.stop()


def test_urdf_path_resolution(tmp_path: Path) -> None:
    assert resolve_urdf(KinematicsConfig(), tmp_path).name == "needle_robot.urdf"
    assert resolve_urdf(KinematicsConfig(), tmp_path).exists()
    custom = KinematicsConfig(urdf_path="robots/other.urdf")
    assert resolve_urdf(custom, tmp_path) == tmp_path / "robots/other.urdf"
