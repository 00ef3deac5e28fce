"""The BRP convention's names and codes (ProstateBRP's BRPRobotComm), and what is pushed to
every client unasked, against a fake procedure."""

from __future__ import annotations

import asyncio
import os
import socket
from collections.abc import AsyncIterator

import numpy as np
import pytest
import pytest_asyncio
from hypothesis import given, settings
from hypothesis import strategies as st

from needled.igtl import codec
from needled.igtl.brp import Moved, StateChanged
from needled.igtl.server import IgtlServer
from needled.igtl.settings import IgtlConfig

from .test_igtl import FakeRobot, _read, _start, _status

OK, DENIED, NOT_READY = codec.STATUS_OK, codec.STATUS_ACCESS_DENIED, codec.STATUS_NOT_READY


@given(st.binary(max_size=4096))
@settings(max_examples=200)
def test_compiled_crc64_is_the_table_definition(data: bytes) -> None:
    assert codec.crc64(data) == codec.crc64_python(data)


def test_crc64_of_a_large_body() -> None:
    data = os.urandom(300_000)
    assert codec.crc64(data) == codec.crc64_python(data)


@pytest_asyncio.fixture
async def link() -> AsyncIterator[
    tuple[IgtlServer, FakeRobot, asyncio.StreamReader, asyncio.StreamWriter]
]:
    srv, robot = await _start()
    reader, writer = await asyncio.open_connection("127.0.0.1", srv.port)
    yield srv, robot, reader, writer
    writer.close()
    await srv.stop()


async def _enter(
    reader: asyncio.StreamReader, writer: asyncio.StreamWriter, phase: str, ident: int = 1
) -> codec.Status:
    """Send CMD_<ident> <phase>; the workphase's own STATUS (after ACK and CURRENT_STATUS)."""
    writer.write(codec.encode("STRING", f"CMD_{ident}", codec.encode_string(phase)))
    h, body = await _read(reader)
    assert (h.type, h.device, codec.decode_string(body)) == ("STRING", f"ACK_{ident}", phase)
    name, entered = await _status(reader)
    assert (name, entered.code, entered.error_name) == ("CURRENT_STATUS", OK, phase)
    name, ready = await _status(reader)
    assert name == phase
    return ready


# (procedure state, registered, workphase) -> (code, error name) of the workphase's STATUS
READINESS = [
    ("UNCALIBRATED", False, "START_UP", OK, ""),
    ("FAULT", False, "START_UP", NOT_READY, "FAULT"),
    ("UNCALIBRATED", True, "TARGETING", DENIED, "NOT_CALIBRATED"),
    ("CALIBRATING", True, "TARGETING", DENIED, "NOT_CALIBRATED"),
    ("READY", False, "TARGETING", DENIED, "NOT_REGISTERED"),
    ("READY", True, "TARGETING", OK, ""),
    ("INSERTED", True, "TARGETING", NOT_READY, "NEEDLE_IN"),
    ("ESTOP", True, "TARGETING", NOT_READY, "ESTOP"),
    ("READY", True, "MOVE_TO_TARGET", DENIED, "NO_PLAN"),
    ("PLANNED", True, "MOVE_TO_TARGET", NOT_READY, "APPROVAL_REQUIRED"),
    ("POSITIONING", True, "MOVE_TO_TARGET", NOT_READY, "MOVING"),
    ("POSITIONED", True, "MOVE_TO_TARGET", OK, ""),
    ("READY", True, "MANUAL", DENIED, "PANEL_ONLY"),
    ("READY", True, "PLANNING", OK, ""),
    ("UNCALIBRATED", False, "CALIBRATION", OK, ""),
]


@pytest.mark.asyncio
@pytest.mark.parametrize(("state", "registered", "phase", "code", "name"), READINESS)
async def test_each_workphase_answers_the_robots_readiness(
    link: tuple[IgtlServer, FakeRobot, asyncio.StreamReader, asyncio.StreamWriter],
    state: str,
    registered: bool,
    phase: str,
    code: int,
    name: str,
) -> None:
    _srv, robot, reader, writer = link
    robot.state = state
    robot.T_scanner_robot = np.eye(4) if registered else None
    ready = await _enter(reader, writer, phase)
    assert (ready.code, ready.error_name) == (code, name), ready
    assert robot.stops == []  # nothing but STOP acts on the robot


@pytest.mark.asyncio
async def test_queries_of_the_reference(
    link: tuple[IgtlServer, FakeRobot, asyncio.StreamReader, asyncio.StreamWriter],
) -> None:
    _srv, robot, reader, writer = link
    robot.state = "POSITIONED"
    await _enter(reader, writer, "TARGETING")
    writer.write(codec.encode("STRING", "CURRENT_STATUS", codec.encode_string("")))
    name, st = await _status(reader)
    assert (name, st.code, st.error_name) == ("TARGETING", OK, "POSITIONED")
    writer.write(codec.encode("GET_STATUS", "", b""))
    assert (await _status(reader))[0] == "TARGETING"
    writer.write(codec.encode("STRING", "CURRENT_POSITION", codec.encode_string("")))
    h, body = await _read(reader)
    assert (h.type, h.device) == ("TRANSFORM", "CURRENT_POSITION")
    flags = {}
    for _ in range(2):
        h, body = await _read(reader)
        flags[h.device] = codec.decode_string(body)
    assert flags == {"IS_IN_TARGETING_POS": "1", "HAS_REACHED_TARGET": "0"}
    robot.state = "INSERTED"
    writer.write(codec.encode("STRING", "HAS_REACHED_TARGET", codec.encode_string("")))
    h, body = await _read(reader)
    assert (h.device, codec.decode_string(body)) == ("HAS_REACHED_TARGET", "1")
    robot.pose = None  # not calibrated: no position, and a STATUS that says so
    writer.write(codec.encode("GET_TRANSFOR", "CURRENT_POSITION", b""))
    name, st = await _status(reader)
    assert (name, st.code, st.error_name) == ("CURRENT_POSITION", NOT_READY, "NO_POSITION")
    # The navigation software's own STATUS is taken in silence; the next request is served.
    writer.write(codec.encode("STATUS", "TARGETING", codec.encode_status(OK)))
    writer.write(codec.encode("STRING", "IS_IN_TARGETING_POS", codec.encode_string("")))
    h, body = await _read(reader)
    assert (h.device, codec.decode_string(body)) == ("IS_IN_TARGETING_POS", "1")


@pytest.mark.asyncio
async def test_needle_pose_is_recorded_and_retraction_waits_for_the_clinician(
    link: tuple[IgtlServer, FakeRobot, asyncio.StreamReader, asyncio.StreamWriter],
) -> None:
    _srv, robot, reader, writer = link
    robot.state = "INSERTED"
    seen = np.eye(4)
    seen[:3, 3] = [1.0, 2.0, -40.0]
    for ident, prefix in enumerate(("NPOS", "NPOSE")):
        writer.write(codec.encode("TRANSFORM", f"{prefix}_{ident}", codec.encode_transform(seen)))
        assert (await _read(reader))[0].device == f"ACK_{ident}"
        _name, st = await _status(reader)
        assert st.code == OK and "0.40 mm" in st.message
    assert len(robot.needle_poses) == 2 and np.allclose(robot.needle_poses[0], seen)
    writer.write(codec.encode("STRING", "RETRACT_NEEDLE", codec.encode_string("")))
    assert (await _status(reader))[0:1] == ("ACK_RETRACT_NEEDLE",)
    name, st = await _status(reader)
    assert (name, st.code, st.error_name) == ("RETRACT_NEEDLE", NOT_READY, "BY_HAND")
    # The clinician confirms the retraction at the panel: Slicer hears it is done.
    robot.state = "RETRACTED"
    await robot.feed.put(StateChanged("INSERTED", "RETRACTED", "needle withdrawn by nurse"))
    name, st = await _status(reader)
    assert (name, st.error_name) == ("CURRENT_STATUS", "RETRACTED")
    name, st = await _status(reader)
    assert (name, st.code) == ("RETRACT_NEEDLE", OK) and "nurse" in st.message


@pytest.mark.asyncio
async def test_state_changes_and_positions_are_pushed(
    link: tuple[IgtlServer, FakeRobot, asyncio.StreamReader, asyncio.StreamWriter],
) -> None:
    srv, robot, reader, _writer = link
    await robot.feed.put(StateChanged("PLANNED", "POSITIONING", "plan 1 approved by clinician"))
    name, st = await _status(reader)
    assert (name, st.code, st.error_name) == ("CURRENT_STATUS", OK, "POSITIONING")
    assert "approved by clinician" in st.message
    # One second of motion reported at 50 Hz: CURRENT_POSITION at the configured 10 Hz.
    for i in range(50):
        await robot.feed.put(Moved(True, 100.0 + i * 0.02))
    await robot.feed.put(Moved(False, 101.0))
    await robot.feed.put(StateChanged("POSITIONING", "POSITIONED", "plan 1 reached"))
    await robot.feed.put(StateChanged("POSITIONED", "FAULT", "following error"))
    seen: list[tuple[str, str]] = []
    while not seen or seen[-1] != ("STATUS", "EMERGENCY"):
        h, _ = await asyncio.wait_for(_read(reader), 2.0)
        seen.append((h.type, h.device))
    during = seen[: seen.index(("STRING", "IS_IN_TARGETING_POS"))]
    assert during == [("TRANSFORM", "CURRENT_POSITION")] * 11  # 10 while moving, 1 stopped
    tail = seen[len(during) :]
    assert ("STATUS", "MOVE_TO_TARGET") in tail and ("STATUS", "CURRENT_STATUS") in tail
    assert srv.pushes_dropped == 0


@pytest.mark.asyncio
async def test_the_stop_status_is_pushed_once_the_robot_has_stopped_not_when_it_latches(
    link: tuple[IgtlServer, FakeRobot, asyncio.StreamReader, asyncio.StreamWriter],
) -> None:
    _srv, robot, reader, _writer = link
    robot.halted.clear()  # latched, the MCU's STOP acknowledgment still to come
    await robot.feed.put(StateChanged("POSITIONING", "ESTOP", "rest: STOP from the panel"))
    name, st = await _status(reader)
    assert (name, st.code, st.error_name) == ("CURRENT_STATUS", codec.STATUS_PANICK_MODE, "ESTOP")
    with pytest.raises(TimeoutError):
        await asyncio.wait_for(_read(reader), 0.3)  # no "STOP OK" while the motors may move
    robot.halted.set()
    name, st = await asyncio.wait_for(_status(reader), 2.0)
    assert (name, st.code, st.error_name) == ("STOP", OK, "ESTOP")
    assert st.message == "rest: STOP from the panel"


@pytest.mark.asyncio
async def test_a_client_that_does_not_read_misses_pushes_the_others_get_them() -> None:
    srv, robot = await _start(IgtlConfig(max_push_backlog_bytes=4096))
    deaf = socket.socket()
    deaf.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # before connect: the window
    deaf.setblocking(False)
    await asyncio.get_running_loop().sock_connect(deaf, ("127.0.0.1", srv.port))
    reader, writer = await asyncio.open_connection("127.0.0.1", srv.port)
    received = 0

    async def read_all() -> None:
        nonlocal received
        while True:
            h, _ = await _read(reader)
            received += h.device == "CURRENT_POSITION"

    reading = asyncio.create_task(read_all())
    try:
        await asyncio.sleep(0.05)
        pushes = 5000  # ~530 kB: far more than the deaf client's buffers hold
        for i in range(pushes):
            await robot.feed.put(Moved(True, float(i)))
            if i % 20 == 0:
                await asyncio.sleep(0.002)  # as reports come: a reading client keeps up
        await asyncio.sleep(0.5)
        # The deaf client's pushes were dropped; the reading client got (nearly) all of its.
        assert srv.pushes_dropped > pushes / 2
        assert received >= 0.9 * pushes, received
    finally:
        reading.cancel()
        writer.close()
        deaf.close()
        await srv.stop()
