"""The other markers vouch for the needle-hub's disc while the robot stands at its plan."""

from __future__ import annotations

import numpy as np
import pytest

from needled.events import EventBus
from needled.kinematics.ik import ClosedFormIK
from needled.kinematics.model import RobotModel
from needled.kinematics.settings import KinematicsConfig
from needled.procedure.depth import REFUTED_FRAMES, LiveDepth
from needled.procedure.hubcheck import HubWitness
from needled.vision.markers import MarkerModel
from needled.vision.measure import JointReading
from needled.vision.pipeline import VISION_REJECT, JointMeasurement

HUB, PARTNER = "Joint_4_1", "Joint_3_1"


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.load()


@pytest.fixture(scope="module")
def pose(robot: RobotModel) -> dict[str, float]:
    """A plan's joints, every one of them (the tilts included): a tilted needle line."""
    ik = ClosedFormIK(robot, KinematicsConfig())
    r = ik.solve_line((12.0, -8.0, -45.0), (7.0, -3.0, 0.0))
    assert r.reachable, r.reason
    assert abs(r.joints["Joint_2_1"]) > 0.05  # rad: the hub rides the tilt
    return r.joints


def _camera(points_m: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, tuple]:
    """The points as a camera placed anywhere sees them (mm): distances are all that count."""
    a = rng.normal(size=3)
    a /= np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    rot = np.eye(3) + np.sin(0.7) * k + (1 - np.cos(0.7)) * k @ k
    t = rng.normal(0, 200, 3)
    return {n: tuple(rot @ (p * 1000.0) + t) for n, p in points_m.items()}


def _frame(points: dict[str, tuple], push_m: float, t_s: float = 10.0) -> JointMeasurement:
    hub = JointReading(HUB, push_m, 6e-4, False, 60.0, 0.6, 1, True)
    rows = tuple((n, float(x), float(y), float(z)) for n, (x, y, z) in sorted(points.items()))
    return JointMeasurement(0, t_s, 30.0, 5.0, (hub,), tuple(sorted(points)), rows, ())


def test_the_hub_where_the_model_puts_it_stands_and_a_disc_elsewhere_is_refuted(
    robot: RobotModel, pose: dict[str, float]
) -> None:
    markers = MarkerModel.from_robot_model(robot)
    witness = HubWitness(lambda: robot, HUB, PARTNER, tolerance_mm=10.0)
    rng = np.random.default_rng(3)
    push_m = 0.03
    truth = markers.centres_m({**pose, HUB: push_m})
    seen = _camera(truth, rng)
    assert not witness.refutes(_frame(seen, push_m), push_m, pose)
    # The as-built robot before identification: every disc 1.5 mm off (5 sigma of the
    # hand placement), the hub's place still stands.
    off = {n: tuple(np.add(p, rng.normal(0, 1.5 / np.sqrt(3), 3))) for n, p in seen.items()}
    assert not witness.refutes(_frame(off, push_m), push_m, pose)
    # A disc of the hub's colour as far from the Joint_3_1 disc as a push of 5 mm puts the
    # hub (so its reading is a valid 5 mm push), but on the other side of it.
    wrong_push = 0.005
    hub5 = markers.centres_m({**pose, HUB: wrong_push})
    ref = np.asarray(seen[PARTNER])
    radius = float(np.linalg.norm(hub5[HUB] - hub5[PARTNER]) * 1000.0)
    away = ref - (np.asarray(seen[HUB]) - ref) / np.linalg.norm(np.asarray(seen[HUB]) - ref)
    wrong = {**seen, HUB: tuple(ref + (away - ref) * radius)}
    assert witness.refutes(_frame(wrong, wrong_push), wrong_push, pose)


@pytest.mark.asyncio
async def test_live_depth_leaves_refuted_frames_out_and_tells_the_camera(
    robot: RobotModel, pose: dict[str, float]
) -> None:
    markers = MarkerModel.from_robot_model(robot)
    bus = EventBus()
    rejects = bus.subscribe(VISION_REJECT.name, maxsize=8)
    depth = LiveDepth(bus, HUB, HubWitness(lambda: robot, HUB, PARTNER, tolerance_mm=10.0))
    rng = np.random.default_rng(4)
    seen = _camera(markers.centres_m({**pose, HUB: 0.03}), rng)
    far = {**seen, HUB: tuple(np.add(seen[HUB], (60.0, 0.0, 0.0)))}
    depth.take(_frame(far, 0.005, 10.0))  # not standing at a plan: no witness asked
    assert depth.latest(10.0) is not None
    depth.pose = pose
    for k in range(REFUTED_FRAMES):
        depth.take(_frame(far, 0.005, 11.0 + k / 30.0))
    newest = 11.0 + (REFUTED_FRAMES - 1) / 30.0
    assert depth.latest(newest) is None and depth.refuted(newest)
    assert rejects.get_nowait().payload == HUB
    depth.take(_frame(seen, 0.03, newest + 0.1))
    got = depth.latest(newest + 0.1)
    assert got is not None and got.q_m == pytest.approx(0.03)
