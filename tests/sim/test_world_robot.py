"""The simulated robot is built from the robot's design (URDF and config), not from facts in
code: another URDF gives another simulated robot."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from needled.kinematics.model import DEFAULT_URDF
from needled.kinematics.service import Kinematics
from needled.kinematics.settings import KinematicsConfig
from needled.sim.motors import SimMotors
from needled.sim.settings import SimMotorsConfig


def _longer_racks(tmp: Path) -> Path:
    """The shipped URDF with every prismatic joint's travel 1.25 times as long."""
    text = DEFAULT_URDF.read_text()

    def scale(block: re.Match[str]) -> str:
        return re.sub(
            r'(lower|upper)="([^"]+)"',
            lambda m: f'{m.group(1)}="{float(m.group(2)) * 1.25:.9g}"',
            block.group(0),
        )

    text = re.sub(r'<joint [^>]*type="prismatic".*?</joint>', scale, text, flags=re.S)
    out = tmp / "longer.urdf"
    out.write_text(text)
    return out


def _motors(cfg: KinematicsConfig) -> tuple[SimMotors, Kinematics]:
    kin = Kinematics(cfg)
    kin.build()
    assert kin.model is not None and kin.steps is not None
    return SimMotors.from_robot(
        SimMotorsConfig(), np.random.default_rng(1), kin.steps, kin.model
    ), kin


def test_another_urdf_builds_another_simulated_robot(tmp_path: Path) -> None:
    shipped, kin = _motors(KinematicsConfig())
    scaled, kin2 = _motors(KinematicsConfig(urdf_path=str(_longer_racks(tmp_path))))
    assert kin.model is not None and kin2.model is not None
    for m, model in ((shipped, kin.model), (scaled, kin2.model)):
        for t in m.truth():
            # Units from the URDF's joint types, joints from the config's motor table.
            assert t.unit == ("rad" if model.joints[t.joint].kind == "revolute" else "m")
    # The scaled prismatic limits give the sim's racks a longer travel (in steps).
    assert scaled._travel != shipped._travel
    span = {j: hi - lo for j, (lo, hi) in zip(scaled._joints, scaled._travel, strict=True)}
    span0 = {j: hi - lo for j, (lo, hi) in zip(shipped._joints, shipped._travel, strict=True)}
    assert any(span[j] > span0[j] for j in span)
