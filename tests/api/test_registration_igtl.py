"""Scanner frames: fiducial registration over REST, and OpenIGTLink (BRP) in the daemon."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest

from needled.daemon import Daemon
from needled.igtl import codec

PLANNER = {"Authorization": "Bearer planner-dev"}


def _rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


@pytest.mark.asyncio
async def test_fiducial_registration_recovers_a_known_transform(
    daemon: Daemon, client: httpx.AsyncClient
) -> None:
    rng = np.random.default_rng(5)
    R, t = _rot_z(30.0), np.array([120.0, -40.0, 210.0])
    robot = rng.uniform(-60, 60, size=(6, 3))
    scanner = (robot - t) @ R  # robot = R @ scanner + t
    noisy = scanner + rng.normal(0, 0.3, scanner.shape)
    body = {
        "frame": "scanner_lps",
        "fiducials": [
            {"robot_mm": list(r), "scanner_mm": list(s)} for r, s in zip(robot, noisy, strict=True)
        ],
        "fle_mm": 0.3 * np.sqrt(3),
    }
    r = await client.post("/api/v1/registration", headers=PLANNER, json=body)
    assert r.status_code == 200, r.json()
    reg = r.json()
    assert 0.1 < reg["fre_mm"] < 1.0 and reg["expected_fre_mm"] > 0
    T = np.array(reg["T_robot_scanner"])
    assert np.allclose(T[:3, :3], R, atol=0.02) and np.allclose(T[:3, 3], t, atol=1.5)
    # a target sent in scanner LPS lands where the registration says (robot frame)
    loaded = (await client.get("/api/v1/registration", headers=PLANNER)).json()
    assert loaded["loaded"] and loaded["frame"] == "scanner_lps"
    p = daemon.service.frames.to_robot_point(tuple(scanner[0]), "scanner_lps")
    assert np.allclose(p, robot[0], atol=1.5)


@pytest.mark.asyncio
async def test_degenerate_or_missing_registration_is_refused(
    daemon: Daemon, client: httpx.AsyncClient
) -> None:
    collinear = [{"robot_mm": [i, 0, 0], "scanner_mm": [i, 0, 0]} for i in range(4)]
    r = await client.post(
        "/api/v1/registration",
        headers=PLANNER,
        json={"frame": "scanner_ras", "fiducials": collinear},
    )
    assert r.status_code == 422
    # The shape the OpenAPI declares for every 422 (FastAPI's field errors), not a string.
    [err] = r.json()["detail"]
    assert err["loc"] == ["body", "fiducials"] and "collinear" in err["msg"], err
    assert daemon.service.frames.T_robot_ras is None  # nothing changed
    r = await client.post(
        "/api/v1/targets", headers=PLANNER, json={"frame": "scanner_ras", "target_mm": [0, 0, -30]}
    )
    assert r.status_code == 409 and "registration" in r.json()["detail"]
    for bad in (
        b'{"frame": "robot", "target_mm": [0, 0, NaN]}',
        b'{"frame": "robot", "target_mm": [0, "x", -30]}',
        b'{"frame": "robot", "target_mm": [0, 0, -30000]}',
        b'{"frame": "mri", "target_mm": [0, 0, -30]}',
        b'{"frame": "robot", "target_mm": [0, 0, -30], "speed": 9}',
    ):
        r = await client.post(
            "/api/v1/targets",
            content=bad,
            headers={**PLANNER, "Content-Type": "application/json"},
        )
        assert r.status_code == 422, (bad, r.status_code, r.text)
    assert daemon.state == "UNCALIBRATED"


async def _read(reader: asyncio.StreamReader) -> tuple[codec.Header, bytes]:
    h = codec.decode_header(await reader.readexactly(codec.HEADER_SIZE))
    return h, await reader.readexactly(h.body_size)


async def _status(reader: asyncio.StreamReader) -> tuple[str, codec.Status]:
    h, body = await _read(reader)
    assert h.type == "STATUS", h
    return h.device, codec.decode_status(body)


@pytest.mark.asyncio
async def test_slicer_over_openigtlink(daemon: Daemon) -> None:
    assert daemon.igtl is not None
    reader, writer = await asyncio.open_connection("127.0.0.1", daemon.igtl.port)
    writer.write(codec.encode("STRING", "CMD_1", codec.encode_string("MOVE_TO_TARGET")))
    assert (await _read(reader))[0].device == "ACK_1"
    assert (await _status(reader))[1].error_name == "MOVE_TO_TARGET"  # the workphase entered
    name, status = await _status(reader)
    # Nothing to move to, and only the clinician ever approves a move.
    assert (name, status.code, status.error_name) == ("MOVE_TO_TARGET", 5, "NO_PLAN")
    name, status = await _status(reader)
    assert (name, status.error_name) == ("CURRENT_POSITION", "NO_POSITION")  # not zeroed
    reg = np.eye(4)
    reg[:3, 3] = [10.0, 20.0, 30.0]
    writer.write(codec.encode("TRANSFORM", "CLB_2", codec.encode_transform(reg)))
    assert (await _read(reader))[0].device == "ACK_2"
    name, status = await _status(reader)
    assert (name, status.code) == ("CALIBRATION", codec.STATUS_OK)
    assert daemon.service.frames.T_robot_ras is not None
    assert np.allclose(daemon.service.frames.T_robot_ras[:3, 3], [-10.0, -20.0, -30.0])
    writer.write(codec.encode("TRANSFORM", "TGT_3", codec.encode_transform(np.eye(4))))
    assert (await _read(reader))[0].device == "ACK_3"
    name, status = await _status(reader)
    assert (name, status.error_name) == ("TARGET", "NOT_READY")
    assert "UNCALIBRATED" in status.message
    writer.write(codec.encode("STRING", "CMD_4", codec.encode_string("STOP")))
    assert (await _read(reader))[0].device == "ACK_4"  # at once, before the stop's pushes
    await _read(reader)
    assert daemon.state == "ESTOP"
    writer.close()
