"""The base plate's plane read from the simulated depth image: the base's tilt against the
camera, which its single marker leaves to identification's prior."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from needled.kinematics.base_plate import base_plate
from needled.kinematics.model import RobotModel
from needled.sim.render import SimRenderer
from needled.sim.settings import SimCameraConfig
from needled.vision.baseplane import DepthView, PlaneNotSeen, plate_plane
from needled.vision.markers import MarkerModel

URDF = Path(__file__).resolve().parents[2] / "urdf" / "needle_robot.urdf"


def _views(r: SimRenderer, n: int) -> list[DepthView]:
    out = []
    for k in range(n):
        f = r.render(k / 30.0, lambda _t: {}, seq=k)
        assert f.depth is not None
        out.append(DepthView(f.depth, f.intrinsics, f.depth_unit_mm))
    return out


def _faces_mm(plate_faces: tuple[np.ndarray, ...], rot: np.ndarray, t_mm: np.ndarray) -> list:
    return [(rot @ (c * 1000.0).T).T + t_mm for c in plate_faces]


@pytest.mark.parametrize("tilt_deg", [(5.0, -3.0), (-12.0, 8.0)])
def test_plate_normal_is_the_true_one_from_a_rough_pose(tilt_deg: tuple[float, float]) -> None:
    cfg = SimCameraConfig(tilt_x_deg=tilt_deg[0], tilt_y_deg=tilt_deg[1])
    r = SimRenderer(cfg, MarkerModel.from_urdf(URDF), seed=3)
    truth = r.R_rc.T @ np.array([0.0, 0.0, 1.0])  # the base's up, in the camera frame
    plate = base_plate(RobotModel.load(URDF), margin_m=0.005)
    assert plate is not None and len(plate.faces_m) == 4
    # A guess of the camera pose as rough as identification's first (3 mm, 10 mrad off).
    rough = r.R_rc.T @ pin.exp3(np.array([0.006, -0.008, 0.004]))
    t_mm = -rough @ r.t_rc * 1000.0 + np.array([2.0, -2.0, 1.5])
    seen = plate_plane(_views(r, 3), _faces_mm(plate.faces_m, rough, t_mm), gate_mm=6.0)
    # The camera looks down on the plate: its up is the normal towards the camera.
    err_rad = float(np.arccos(np.clip(seen.normal @ truth, -1.0, 1.0)))
    # One depth per face (the renderer's old way) read the plate 20 mrad or more off.
    assert err_rad < 0.5e-3, (err_rad, seen)
    assert seen.pixels > 20_000
    assert seen.sigma_rad < 0.5e-3


def test_no_plate_in_view_is_said() -> None:
    r = SimRenderer(SimCameraConfig(), MarkerModel.from_urdf(URDF), seed=3)
    plate = base_plate(RobotModel.load(URDF), margin_m=0.005)
    assert plate is not None
    far = _faces_mm(plate.faces_m, np.eye(3), np.array([5000.0, 0.0, 450.0]))
    with pytest.raises(PlaneNotSeen, match="no depth pixel"):
        plate_plane(_views(r, 1), far, gate_mm=6.0)
