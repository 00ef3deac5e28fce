"""The URDF model: required frames, FK at zero, marker contract with the vision helper."""

from __future__ import annotations

import numpy as np
import pytest

from needled.kinematics.model import RobotModel

PAIRS = [
    ("Joint_0", "Ref_0"),
    ("Joint_1_1", "Ref_1"),
    ("Joint_1_2", "Ref_1"),
    ("Joint_3_1", "Ref_2"),
]


def test_zero_pose_needle_vertical_through_origin(model: RobotModel) -> None:
    p = model.needle_points_m(model.neutral_q())
    np.testing.assert_allclose(p["top_guide"], [0, 0, 0.100], atol=1e-12)
    np.testing.assert_allclose(p["bottom_guide"], [0, 0, 0.020], atol=1e-12)
    np.testing.assert_allclose(p["needle_tip_1"], [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(p["needle_tip_2"], [0, 0, 0], atol=1e-12)


def test_thesis_joint_names_and_limits(model: RobotModel) -> None:
    j = model.joints
    assert set(j) == {
        "Joint_0",
        "Joint_1_1",
        "Joint_2_1",
        "Joint_3_1",
        "Joint_4_1",
        "Joint_1_2",
        "Joint_2_2",
        "Joint_3_2",
        "Joint_4_2",
    }
    assert (j["Joint_0"].lower, j["Joint_0"].upper) == (-1.34, 1.34)
    assert j["Joint_1_1"].upper == pytest.approx(0.035)
    assert j["Joint_1_2"].lower == pytest.approx(-0.035)
    assert j["Joint_3_1"].upper == pytest.approx(0.03125)


def test_markers_colours_and_distinct_radii(model: RobotModel) -> None:
    m = model.markers
    assert set(m) == {
        "Joint_0",
        "Joint_1_1",
        "Joint_3_1",
        "Joint_1_2",
        "Joint_4_1",
        "Ref_0",
        "Ref_1",
        "Ref_2",
    }
    assert {m[k].colour for k in ("Joint_0", "Joint_1_1", "Joint_3_1")} == {"red"}
    assert (m["Joint_1_2"].colour, m["Ref_0"].colour) == ("yellow", "green")
    assert m["Joint_4_1"].colour == "magenta"  # the needle hub: a colour of its own
    assert m["Ref_1"].colour == m["Ref_2"].colour == "blue"
    radii = [s.radius_m for s in m.values()]
    assert len(set(radii)) == len(radii)
    assert all(0.005 <= r <= 0.008 for r in radii)


def test_markers_face_up_and_above_the_robot_parts(model: RobotModel) -> None:
    rng = np.random.default_rng(4)
    for _ in range(5):
        # Joint_2_1 excluded: the Joint_3_1 marker sits on the tilt axis (position fixed) but
        # its disc tilts with the needle holder.
        q = {n: rng.uniform(j.lower, j.upper) for n, j in model.joints.items() if n != "Joint_2_1"}
        for name, nrm in model.marker_normals(q).items():
            np.testing.assert_allclose(nrm, [0, 0, 1], atol=1e-12, err_msg=name)


@pytest.mark.parametrize(("joint", "ref"), PAIRS)
def test_marker_distance_depends_on_its_joint_only_and_is_monotonic(
    model: RobotModel, joint: str, ref: str
) -> None:
    rng = np.random.default_rng(7)
    info = model.joints[joint]
    values = np.linspace(info.lower, info.upper, 41)
    curves = []
    for _ in range(6):  # every other joint random, including the passive tilt
        base = {n: rng.uniform(j.lower, j.upper) for n, j in model.joints.items()}
        d = []
        for v in values:
            p = model.marker_positions_m({**base, joint: v})
            d.append(np.linalg.norm(p[joint] - p[ref]))
        curves.append(np.array(d))
        steps = np.diff(d)
        assert (steps > 0).all() or (steps < 0).all()
    for c in curves[1:]:
        np.testing.assert_allclose(c, curves[0], atol=1e-12)
    assert np.ptp(curves[0]) > 0.01  # at least 10 mm of signal over the range


def _rotation_z_to(v: np.ndarray) -> np.ndarray:
    """Rotation taking +z to the unit vector along ``v`` (Rodrigues)."""
    z = v / np.linalg.norm(v)
    axis = np.cross([0.0, 0.0, 1.0], z)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.eye(3)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]]) / s
    ang = np.arctan2(s, z[2])
    return np.eye(3) + np.sin(ang) * k + (1 - np.cos(ang)) * k @ k


def test_markers_visible_from_camera_above(model: RobotModel) -> None:
    """A cylinder of half the marker radius from each disc to a camera 0.45 m above the
    robot hits no collision geometry (frame, carriages, needle) in random poses."""
    import coal
    import pinocchio as pin

    cam = np.array([0.0, 0.0, 0.45])
    gm = model.collision_model
    gd = pin.GeometryData(gm)
    data = model.new_data()
    parent = {
        name: model.model.frames[model.model.getFrameId(spec.parent_link)].parentJoint
        for name, spec in model.markers.items()
    }
    rng = np.random.default_rng(12)
    for _ in range(60):
        q = model.q_from_joints({n: rng.uniform(j.lower, j.upper) for n, j in model.joints.items()})
        pin.forwardKinematics(model.model, data, q)
        pin.updateGeometryPlacements(model.model, data, gm, gd)
        pos = model.marker_positions_m(q)
        for name, spec in model.markers.items():
            v = cam - pos[name]
            length = float(np.linalg.norm(v))
            ray = coal.Cylinder(spec.radius_m / 2, length)
            tf = coal.Transform3s(_rotation_z_to(v), pos[name] + v / 2)
            for k, obj in enumerate(gm.geometryObjects):
                if obj.parentJoint == parent[name] and obj.parentFrame == model.model.getFrameId(
                    spec.parent_link
                ):
                    continue  # the surface the disc lies on
                m = gd.oMg[k]
                res = coal.CollisionResult()
                hit = coal.collide(
                    ray,
                    tf,
                    obj.geometry,
                    coal.Transform3s(m.rotation, m.translation),
                    coal.CollisionRequest(),
                    res,
                )
                assert hit == 0, f"marker {name} hidden by {obj.name}"
