"""The Viser view starts on a free port, follows updates, hands callbacks to the loop."""

from __future__ import annotations

import asyncio
import socket
import urllib.request

import numpy as np
import pinocchio as pin
import pytest

from needled.kinematics.model import RobotModel
from needled.kinematics.settings import KinematicsConfig
from needled.view.scene import RobotScene


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.asyncio
async def test_scene_lifecycle_and_updates(capfd: pytest.CaptureFixture[str]) -> None:
    model = RobotModel.load()
    got: list[tuple[str, dict]] = []
    port = _free_port()
    view = RobotScene(
        KinematicsConfig(), model, port=port, on_request=lambda n, a: got.append((n, a))
    )
    assert not view.running  # __init__ did no I/O
    await view.start()
    try:
        assert view.running
        loop = asyncio.get_running_loop()
        status = await loop.run_in_executor(
            None, lambda: urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5).status
        )
        assert status == 200
        joints = {"Joint_0": 0.4, "Joint_1_1": 0.01, "Joint_3_1": -0.005}
        poses = view.set_measured_joints(joints)
        needle = view._handles["robot"]["needle_1_0"]
        fk = model.needle_points_m(model.q_from_joints(joints))["top_guide"]
        np.testing.assert_allclose(needle.position, fk, atol=1e-9)  # needle centre at the guide
        np.testing.assert_allclose(poses["needle_1_0"][0], fk, atol=1e-9)
        view.set_commanded_joints({"Joint_0": -0.2})
        assert all(h.visible for h in view._handles["ghost"].values())
        view.set_plan(
            (10.0, 0.0, -30.0), (0.0, 0.0, 0.0), ((0.0, 0.0, 100.0), (10.0, 0.0, -30.0)), 30.0
        )
        assert set(view._handles["plan"]) == {"target", "entry", "line", "insertion", "depth"}
        # A GUI callback (viser thread) reaches the daemon loop only via call_soon_threadsafe.
        await loop.run_in_executor(None, view._forward, "stop", {})
        await asyncio.sleep(0.05)
        assert got == [("stop", {})]
        view.set_plan(None)
        assert view._handles["plan"] == {}
        view.set_commanded_joints(None)
        assert not any(h.visible for h in view._handles["ghost"].values())
    finally:
        await view.stop()
    assert not view.running
    await asyncio.sleep(0.2)  # viser's thread says its last word as it ends
    out = capfd.readouterr().out
    assert "viser" not in out, out  # nothing on stdout: no banner, no "Server stopped"


def test_camera_frustum_ignores_marker_noise_but_follows_a_moved_camera() -> None:
    view = RobotScene(KinematicsConfig(), RobotModel.load())  # no server: state only
    r0, t0 = np.eye(3), np.array([0.0, -0.2, 0.4])
    view.set_camera(r0, t0, 0.9, 1.6)
    assert view.camera_pose is not None
    # Marker noise: 0.5 mm and 0.2 degrees keep the frustum where it is drawn.
    view.set_camera(pin.utils.rotate("x", np.deg2rad(0.2)), t0 + np.array([5e-4, 0, 0]), 0.9, 1.6)
    np.testing.assert_array_equal(view.camera_pose[1], t0)
    np.testing.assert_array_equal(view.camera_pose[0], r0)
    # A bumped camera: 5 mm, or 2 degrees, is drawn.
    bumped_m = t0 + np.array([5e-3, 0, 0])
    view.set_camera(r0, bumped_m, 0.9, 1.6)
    np.testing.assert_allclose(view.camera_pose[1], bumped_m)
    turned = pin.utils.rotate("z", np.deg2rad(2.0))
    view.set_camera(turned, bumped_m, 0.9, 1.6)
    np.testing.assert_allclose(view.camera_pose[0], turned)


@pytest.mark.asyncio
async def test_a_busy_view_port_fails_the_start_instead_of_moving() -> None:
    """viser took the next free port without a word, /status naming the configured one."""
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        view = RobotScene(KinematicsConfig(), RobotModel.load(), port=port)
        with pytest.raises(RuntimeError, match=f"cannot listen on 127.0.0.1:{port}"):
            await view.start()
        assert not view.running
