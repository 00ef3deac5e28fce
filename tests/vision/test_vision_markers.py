from __future__ import annotations

import itertools

import numpy as np
import pytest

from needled.vision.markers import MarkerModel

THESIS_MARKERS = {"Joint_0", "Joint_1_1", "Joint_1_2", "Joint_3_1", "Ref_0", "Ref_1", "Ref_2"}
NEEDLE_HUB = "Joint_4_1"  # ours: the optional needle-hub marker the thesis's robot lacked


def test_markers_come_from_the_urdf(markers: MarkerModel) -> None:
    assert set(markers.names) == THESIS_MARKERS | {NEEDLE_HUB}
    radii = {s.name: s.radius_m for s in markers.specs}
    # Same-colour markers must differ in size, or detection cannot tell them apart.
    reds = sorted(radii[n] for n in ("Joint_0", "Joint_1_1", "Joint_3_1"))
    assert all(b / a > 1.05 for a, b in itertools.pairwise(reds))
    for p in markers.poses({}):
        assert np.isclose(np.linalg.norm(p.normal), 1.0)


def test_poses_follow_the_joints(markers: MarkerModel) -> None:
    c0 = markers.centres_m({})
    c1 = markers.centres_m({"Joint_1_1": 0.02})
    # The top side joint moves its marker 20 mm along x and leaves the base marker alone.
    assert np.allclose(c1["Joint_1_1"] - c0["Joint_1_1"], [0.02, 0, 0], atol=1e-12)
    assert np.allclose(c1["Ref_0"], c0["Ref_0"])
    with pytest.raises(KeyError):
        markers.q_of({"Joint_9": 0.0})


def test_agrees_with_the_kinematics_model(markers: MarkerModel) -> None:
    model_mod = pytest.importorskip("needled.kinematics.model")
    robot = model_mod.RobotModel.load()
    rng = np.random.default_rng(4)
    via_robot = MarkerModel.from_robot_model(robot)
    for _ in range(5):
        q = {
            "Joint_0": rng.uniform(-1, 1),
            "Joint_1_1": rng.uniform(-0.03, 0.03),
            "Joint_3_1": rng.uniform(-0.03, 0.03),
        }
        theirs = robot.marker_positions_m(q)
        ours = markers.centres_m(q)
        mine2 = via_robot.centres_m(q)
        for name in ours:
            assert np.allclose(theirs[name], ours[name], atol=1e-12)
            assert np.allclose(mine2[name], ours[name], atol=1e-12)
