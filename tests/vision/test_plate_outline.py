"""The base plate's outline read from the simulated colour image: the base's place across
its plate and its turn about its up, which its single marker leaves to its placement."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pinocchio as pin
import pytest

from needled.kinematics.base_plate import BasePlate, base_plate, outline
from needled.kinematics.model import RobotModel
from needled.sim.optics import AA_FATTEN_PX, along_edges, inset_px
from needled.sim.render import SimRenderer
from needled.sim.settings import SimCameraConfig
from needled.vision.baseplane import DepthView, plate_plane
from needled.vision.markers import MarkerModel
from needled.vision.plateedges import OutlineNotSeen, read_outline

URDF = Path(__file__).resolve().parents[2] / "urdf" / "needle_robot.urdf"


def _views(r: SimRenderer, n: int, colour: bool = True) -> list[DepthView]:
    out = []
    for k in range(n):
        f = r.render(k / 30.0, lambda _t: {}, seq=k)
        assert f.depth is not None
        c = f.colour_bgr if colour else None
        out.append(DepthView(f.depth, f.intrinsics, f.depth_unit_mm, None, c))
    return out


def _plates() -> tuple[BasePlate, BasePlate]:
    robot = RobotModel.load(URDF)
    inner, full = base_plate(robot, 0.005), base_plate(robot, 0.0)
    assert inner is not None and full is not None
    return inner, full


def _rough(r: SimRenderer) -> tuple[np.ndarray, np.ndarray]:
    """A guess of the pose as rough as identification's first (3 mm, 10 mrad off)."""
    rot = r.R_rc.T @ pin.exp3(np.array([0.006, -0.008, 0.004]))
    return rot, -rot @ r.t_rc * 1000.0 + np.array([2.0, -2.0, 1.5])


def test_the_outline_list_is_the_plates_boundary() -> None:
    _inner, full = _plates()
    pts, out = outline(full, 0.002, 0.006)
    # A frame: outer 261 x 208 mm, a 120 x 100 mm hole; not where two bars meet.
    x, y = pts[:, 0] * 1000.0, pts[:, 1] * 1000.0
    outer = (np.abs(np.abs(x) - 130.5) < 1e-6) | (np.abs(np.abs(y) - 104.0) < 1e-6)
    hole = (np.abs(np.abs(x) - 60.0) < 1e-6) & (np.abs(y) <= 50.0)
    hole |= (np.abs(np.abs(y) - 50.0) < 1e-6) & (np.abs(x) <= 60.0)
    assert np.all(outer | hole)
    assert outer.sum() > 400 and hole.sum() > 150
    # Outward: away from the plate's material (out of the frame, into the hole).
    assert np.all(np.einsum("ij,ij->i", out[outer], pts[outer]) > 0)
    assert np.all(np.einsum("ij,ij->i", out[hole], pts[hole]) < 0)


@pytest.mark.parametrize("tilt_deg", [(5.0, -3.0), (-12.0, 8.0)])
def test_the_outline_gives_the_base_place_and_turn(tilt_deg: tuple[float, float]) -> None:
    # A camera reporting its own intrinsics and a depth without scale error: this is the
    # outline reader's own error (the camera's calibration's is the markers' too).
    cfg = SimCameraConfig(
        tilt_x_deg=tilt_deg[0], tilt_y_deg=tilt_deg[1], depth_scale_error_frac=0.0
    )
    r = SimRenderer(cfg, MarkerModel.from_urdf(URDF), seed=3)
    inner, full = _plates()
    rot, t_mm = _rough(r)
    views = _views(r, 3)
    faces_mm = [(rot @ (c * 1000.0).T).T + t_mm for c in inner.faces_m]
    plane = plate_plane(views, faces_mm, gate_mm=6.0)
    seen = read_outline(views, full, plane, rot, t_mm, 16.0, 6.0)
    true_rot, true_t_mm = r.R_rc.T, -r.R_rc.T @ r.t_rc * 1000.0
    c = seen.centre_mm
    miss = true_rot.T @ (seen.rotation @ c + seen.translation_mm - (true_rot @ c + true_t_mm))
    turn_rad = float(pin.log3(true_rot.T @ seen.rotation) @ full.normal)
    assert seen.moved_mm > 1.0  # the guess was millimetres off
    assert np.linalg.norm(miss[:2]) < 0.15, (miss, seen.fit)
    assert abs(turn_rad) < 0.4e-3, (turn_rad, seen.fit)
    assert seen.fit.used > 150
    assert seen.fit.sigma_mm < 0.2 and seen.fit.sigma_rad < 0.3e-3


def test_without_colour_images_the_outline_is_not_read() -> None:
    r = SimRenderer(SimCameraConfig(), MarkerModel.from_urdf(URDF), seed=3)
    inner, full = _plates()
    rot, t_mm = _rough(r)
    views = _views(r, 1, colour=False)
    faces_mm = [(rot @ (c * 1000.0).T).T + t_mm for c in inner.faces_m]
    plane = plate_plane(views, faces_mm, gate_mm=6.0)
    with pytest.raises(OutlineNotSeen, match="no colour image"):
        read_outline(views, full, plane, rot, t_mm, 16.0, 6.0)


def test_a_plate_elsewhere_than_guessed_is_refused() -> None:
    r = SimRenderer(SimCameraConfig(), MarkerModel.from_urdf(URDF), seed=3)
    inner, full = _plates()
    rot, t_mm = _rough(r)
    views = _views(r, 1)
    faces_mm = [(rot @ (c * 1000.0).T).T + t_mm for c in inner.faces_m]
    plane = plate_plane(views, faces_mm, gate_mm=6.0)
    # 40 mm across the plate: its edges are past every search; what steps are found there
    # do not lie on one outline.
    with pytest.raises(OutlineNotSeen, match="miss the base plate's outline"):
        read_outline(views, full, plane, rot, t_mm + rot @ [40.0, 25.0, 0.0], 16.0, 6.0)


@pytest.mark.parametrize("turn_rad", [0.0, 0.3, 1.1])
def test_faces_are_drawn_their_own_size(turn_rad: float) -> None:
    """OpenCV's anti-aliased fill covers ~0.7 px past each edge (0.64 on a diagonal one);
    the renderer's faces are inset by 0.7 px, so a face's coverage is its own area to under
    a tenth of a pixel per edge; and a long edge follows the lens's bend (points along it)."""
    c, s = np.cos(turn_rad), np.sin(turn_rad)
    corners = np.array([[-40.3, -20.1], [40.2, -20.1], [40.2, 20.4], [-40.3, 20.4]])
    uv = corners @ np.array([[c, s], [-s, c]]) + [100.0, 100.0]
    area, perimeter = 80.5 * 40.5, 2 * (80.5 + 40.5)
    excess_px = []
    for poly in (uv, inset_px(uv, AA_FATTEN_PX)):
        img = np.zeros((200, 200), np.uint8)
        cv2.fillPoly(img, [np.round(poly * 16).astype(np.int32)], 255, cv2.LINE_AA, 4)
        excess_px.append((img.astype(float).sum() / 255.0 - area) / perimeter)
    assert excess_px[0] > 0.5 and abs(excess_px[1]) < 0.1, excess_px
    edge = along_edges(np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.02, 0.0]]), 0.005)
    assert len(edge) == 20 + 4 + 21 and np.allclose(edge[1], [0.005, 0.0, 0.0])
