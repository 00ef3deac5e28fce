from __future__ import annotations

import asyncio
import contextlib
import struct
from collections.abc import AsyncIterator

import numpy as np
import pytest
import pytest_asyncio
from hypothesis import given
from hypothesis import strategies as st

from needled.igtl import codec
from needled.igtl.brp import Brp, Moved, Peer, Refused, StateChanged
from needled.igtl.server import IgtlServer
from needled.igtl.settings import IgtlConfig


def test_crc64_check_value() -> None:
    # The catalogued check value of CRC-64/ECMA-182 (as used by OpenIGTLink).
    assert codec.crc64(b"123456789") == 0x6C40DF5F0B497347


def test_transform_wire_order_is_column_major() -> None:
    m = np.eye(4)
    m[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    m[:3, 3] = [10.5, -2.0, 30.0]
    raw = codec.encode_transform(m)
    assert struct.unpack(">12f", raw)[:3] == (0.0, 1.0, 0.0)  # first column
    assert np.allclose(codec.decode_transform(raw), m)


def test_nan_transform_refused() -> None:
    raw = struct.pack(">12f", *([float("nan")] + [0.0] * 11))
    with pytest.raises(codec.CodecError, match="NaN"):
        codec.decode_transform(raw)


@given(st.text(max_size=200))
def test_string_round_trip(text: str) -> None:
    assert codec.decode_string(codec.encode_string(text)) == text


@given(st.binary(min_size=codec.HEADER_SIZE, max_size=codec.HEADER_SIZE))
def test_garbage_headers_never_crash_the_decoder(raw: bytes) -> None:
    with contextlib.suppress(codec.CodecError):
        codec.decode_header(raw)


def test_header_round_trip_and_version_2_content() -> None:
    msg = codec.encode("STRING", "CMD_001", codec.encode_string("START_UP"), 12.5)
    h = codec.decode_header(msg[: codec.HEADER_SIZE])
    assert (h.version, h.type, h.device, h.timestamp_s) == (1, "STRING", "CMD_001", 12.5)
    assert h.crc == codec.crc64(msg[codec.HEADER_SIZE :])
    content = codec.encode_string("X")
    body = codec.EXT_HEADER.pack(12, 0, 0, 7) + content
    h2 = codec.Header(2, "STRING", "CMD_1", 0.0, len(body), codec.crc64(body))
    assert codec.content_of(h2, body) == content


class FakeRobot:
    """The procedure's side of the convention, set by hand; events fed through a queue."""

    def __init__(self) -> None:
        self.state = "READY"
        self.T_scanner_robot: np.ndarray | None = None
        self.stops: list[str] = []
        self.needle_poses: list[np.ndarray] = []
        self.pose: np.ndarray | None = np.eye(4)
        self.feed: asyncio.Queue[StateChanged | Moved] = asyncio.Queue()
        # Set when the shutdown a latch started has ended (the fake's MCU holds).
        self.halted = asyncio.Event()
        self.halted.set()

    @property
    def registered(self) -> bool:
        return self.T_scanner_robot is not None

    async def stop(self, workphase: str, peer: Peer) -> None:
        self.stops.append(workphase)
        self.state = "ESTOP"

    async def stopped(self) -> None:
        await self.halted.wait()

    async def register(self, T_scanner_robot_mm: np.ndarray) -> None:
        self.T_scanner_robot = T_scanner_robot_mm

    async def target(
        self, target_mm: np.ndarray, entry_mm: np.ndarray | None
    ) -> tuple[np.ndarray, str]:
        if target_mm[2] > 0:
            raise Refused(codec.STATUS_CONFIG_ERROR, "UNREACHABLE", "above the skin", sub=3)
        pose = np.eye(4)
        pose[:3, 3] = target_mm
        return pose, "plan 1"

    async def needle_pose(self, T_scanner_needle_mm: np.ndarray, peer: Peer) -> str:
        self.needle_poses.append(T_scanner_needle_mm)
        return "needle tip 0.40 mm from plan 1's target"

    def position(self) -> np.ndarray | None:
        return self.pose

    async def events(self) -> AsyncIterator[StateChanged | Moved]:
        while True:
            yield await self.feed.get()


async def _start(cfg: IgtlConfig | None = None) -> tuple[IgtlServer, FakeRobot]:
    robot = FakeRobot()
    srv = IgtlServer(Brp(robot, position_push_hz=10.0), port=0, cfg=cfg)
    await srv.start()
    return srv, robot


@pytest_asyncio.fixture
async def server() -> AsyncIterator[tuple[IgtlServer, FakeRobot]]:
    srv, robot = await _start()
    yield srv, robot
    await srv.stop()


async def _read(reader: asyncio.StreamReader) -> tuple[codec.Header, bytes]:
    h = codec.decode_header(await reader.readexactly(codec.HEADER_SIZE))
    return h, await reader.readexactly(h.body_size)


async def _status(reader: asyncio.StreamReader) -> tuple[str, codec.Status]:
    h, body = await _read(reader)
    assert h.type == "STATUS", h
    return h.device, codec.decode_status(body)


@pytest.mark.asyncio
async def test_burst_of_commands_every_one_acknowledged_in_order(
    server: tuple[IgtlServer, FakeRobot],
) -> None:
    srv, robot = server
    reader, writer = await asyncio.open_connection("127.0.0.1", srv.port)
    phases = ["START_UP", "PLANNING", "CALIBRATION", "PLANNING", "STOP"] * 40
    writer.write(
        b"".join(
            codec.encode("STRING", f"CMD_{i:04d}", codec.encode_string(p))
            for i, p in enumerate(phases)
        )
    )
    await writer.drain()
    acks = []
    for phase in phases:
        h, body = await _read(reader)
        assert h.type == "STRING"
        acks.append((h.device, codec.decode_string(body)))
        # As the reference robot: the workphase entered, then its own STATUS.
        name, entered = await _status(reader)
        assert (name, entered.code, entered.error_name) == ("CURRENT_STATUS", 1, phase)
        name, ready = await _status(reader)
        assert name == phase
        # After the first STOP the fake robot is latched: START_UP says so.
        latched = robot.stops and phase == "START_UP"
        assert ready.code == (codec.STATUS_NOT_READY if latched else codec.STATUS_OK), ready
    assert acks == [(f"ACK_{i:04d}", p) for i, p in enumerate(phases)]
    assert robot.stops == ["STOP"] * 40
    writer.close()


@pytest.mark.asyncio
async def test_registration_target_and_position(server: tuple[IgtlServer, FakeRobot]) -> None:
    srv, robot = server
    reader, writer = await asyncio.open_connection("127.0.0.1", srv.port)
    reg = np.eye(4)
    reg[:3, 3] = [1, 2, 3]
    writer.write(codec.encode("TRANSFORM", "CLB_1", codec.encode_transform(reg)))
    h, body = await _read(reader)
    assert h.device == "ACK_1" and np.allclose(codec.decode_transform(body), reg)
    name, st = await _status(reader)
    assert (name, st.code) == ("CALIBRATION", codec.STATUS_OK)
    assert robot.T_scanner_robot is not None
    assert np.allclose(robot.T_scanner_robot, reg)

    tgt = np.eye(4)
    tgt[:3, 3] = [0, 0, -40]
    writer.write(codec.encode("TRANSFORM", "TGT_2", codec.encode_transform(tgt)))
    assert (await _read(reader))[0].device == "ACK_2"
    name, st = await _status(reader)
    assert (name, st.code) == ("TARGET", codec.STATUS_OK)
    h, body = await _read(reader)
    assert h.device == "REACHABLE_TARGET" and np.allclose(codec.decode_transform(body), tgt)

    bad = tgt.copy()
    bad[2, 3] = 5.0
    writer.write(codec.encode("TRANSFORM", "TGT_3", codec.encode_transform(bad)))
    assert (await _read(reader))[0].device == "ACK_3"
    name, st = await _status(reader)
    assert (name, st.code, st.subcode, st.error_name) == ("TARGET", 10, 3, "UNREACHABLE")
    assert "skin" in st.message

    for query in ("GET_TRANS", "GET_TRANSFOR"):  # the spec's 12-byte name, and the short one
        writer.write(codec.encode(query, "CURRENT_POSITION", b""))
        h, body = await _read(reader)
        assert h.device == "CURRENT_POSITION" and np.allclose(
            codec.decode_transform(body), np.eye(4)
        )
    writer.close()


@pytest.mark.asyncio
async def test_corrupt_body_is_reported_not_executed(server: tuple[IgtlServer, FakeRobot]) -> None:
    srv, robot = server
    reader, writer = await asyncio.open_connection("127.0.0.1", srv.port)
    msg = bytearray(codec.encode("STRING", "CMD_9", codec.encode_string("EMERGENCY")))
    msg[-1] ^= 0xFF
    writer.write(bytes(msg) + codec.encode("STRING", "CMD_10", codec.encode_string("STOP")))
    _, st = await _status(reader)
    assert st.code == codec.STATUS_CHECKSUM_ERROR
    h, _body = await _read(reader)  # the next, intact message is still served
    assert h.device == "ACK_10"
    await _read(reader)
    assert robot.stops == ["STOP"]
    writer.close()


@pytest.mark.asyncio
async def test_garbage_header_closes_that_connection_only(
    server: tuple[IgtlServer, FakeRobot],
) -> None:
    srv, _robot = server
    reader, writer = await asyncio.open_connection("127.0.0.1", srv.port)
    writer.write(b"\xff" * codec.HEADER_SIZE)
    status = codec.decode_status((await _read(reader))[1])
    assert status.error_name == "BAD_HEADER"
    assert await reader.read() == b""  # closed
    reader2, writer2 = await asyncio.open_connection("127.0.0.1", srv.port)
    writer2.write(codec.encode("STRING", "CMD_1", codec.encode_string("START_UP")))
    assert (await _read(reader2))[0].device == "ACK_1"
    writer2.close()
    assert srv.errors == 1
