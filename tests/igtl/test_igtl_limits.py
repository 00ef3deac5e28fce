"""OpenIGTLink against a misbehaving network (issue 14): a connection limit, messages that
must arrive whole, a body bound, and peers beyond loopback only by address, with a role."""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import AsyncIterator

import numpy as np
import pytest
import pytest_asyncio

from needled.igtl import codec
from needled.igtl.server import IgtlServer, peer_role
from needled.igtl.settings import IgtlConfig, IgtlPeer

from .test_igtl import FakeRobot, _read
from .test_igtl import _start as _server


@pytest_asyncio.fixture
async def limited() -> AsyncIterator[tuple[IgtlServer, FakeRobot]]:
    srv, robot = await _server(IgtlConfig(max_connections=4, message_timeout_s=0.3))
    yield srv, robot
    await srv.stop()


async def _closed_by_server(reader: asyncio.StreamReader, within_s: float = 2.0) -> bool:
    try:
        return await asyncio.wait_for(reader.read(1), within_s) == b""
    except (TimeoutError, ConnectionError):
        return False


async def _command_ok(port: int) -> bool:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        writer.write(codec.encode("STRING", "CMD_1", codec.encode_string("START_UP")))
        h, _ = await asyncio.wait_for(_read(reader), 2.0)
        return h.device == "ACK_1"
    finally:
        writer.close()


@pytest.mark.asyncio
async def test_connections_beyond_the_limit_are_closed_at_once(
    limited: tuple[IgtlServer, FakeRobot],
) -> None:
    srv, _ = limited
    held = [await asyncio.open_connection("127.0.0.1", srv.port) for _ in range(4)]
    await asyncio.sleep(0.1)
    extra = [await asyncio.open_connection("127.0.0.1", srv.port) for _ in range(40)]
    assert all([await _closed_by_server(r) for r, _ in extra])
    assert srv.refused == 40 and len(srv._clients) == 4
    # The four held ones are served still; one let go makes room for a newcomer.
    r, w = held[0]
    w.write(codec.encode("STRING", "CMD_7", codec.encode_string("PLANNING")))
    assert (await _read(r))[0].device == "ACK_7"
    for _, w in held:
        w.close()
    await asyncio.sleep(0.1)
    assert await _command_ok(srv.port)


@pytest.mark.asyncio
async def test_a_message_stopped_half_way_costs_its_connection_silence_does_not(
    limited: tuple[IgtlServer, FakeRobot],
) -> None:
    srv, _ = limited
    silent_r, silent_w = await asyncio.open_connection("127.0.0.1", srv.port)
    half_r, half_w = await asyncio.open_connection("127.0.0.1", srv.port)
    msg = codec.encode("STRING", "CMD_1", codec.encode_string("START_UP"))
    half_w.write(msg[:20])  # part of a header, then nothing
    body_r, body_w = await asyncio.open_connection("127.0.0.1", srv.port)
    body_w.write(msg[:-3])  # the header and part of the body
    assert await _closed_by_server(half_r)
    assert await _closed_by_server(body_r)
    assert srv.timed_out == 2
    # Silent for far longer than the message timeout, and still served.
    silent_w.write(msg)
    assert (await _read(silent_r))[0].device == "ACK_1"
    for w in (silent_w, half_w, body_w):
        w.close()


@pytest.mark.asyncio
async def test_a_body_over_the_bound_is_refused_before_it_is_read() -> None:
    srv, _ = await _server(IgtlConfig(max_body_bytes=4096))
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", srv.port)
        big = codec.encode("STRING", "CMD_1", codec.encode_string("x" * 5000))
        writer.write(big[: codec.HEADER_SIZE])  # announces 5000+ bytes: never buffered
        h, body = await _read(reader)
        status = codec.decode_status(body)
        assert h.type == "STATUS" and status.error_name == "BAD_HEADER"
        assert "exceeds 4096" in status.message
        assert await _closed_by_server(reader)
        writer.close()
    finally:
        await srv.stop()


def test_peer_roles_by_address() -> None:
    cfg = IgtlConfig(
        peers=(
            IgtlPeer(network="10.1.2.3", role="planner"),
            IgtlPeer(network="10.1.0.0/16"),
        )
    )
    assert peer_role("127.0.0.1", cfg) == "planner"
    assert peer_role("::1", cfg) == "planner"
    assert peer_role("10.1.2.3", cfg) == "planner"
    assert peer_role("::ffff:10.1.2.3", cfg) == "planner"  # a dual-stack socket's view
    assert peer_role("10.1.9.9", cfg) == "observer"
    assert peer_role("192.168.0.5", cfg) is None  # anyone else on the network: refused
    assert peer_role("", cfg) is None
    with pytest.raises(ValueError, match="not an address or network"):
        IgtlPeer(network="scanner-room")


@pytest.mark.asyncio
async def test_an_observer_may_query_and_stop_but_not_register_or_target() -> None:
    srv, robot = await _server(IgtlConfig(loopback_role="observer"))
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", srv.port)
        reg = np.eye(4)
        writer.write(codec.encode("TRANSFORM", "CLB_1", codec.encode_transform(reg)))
        assert (await _read(reader))[0].device == "ACK_1"
        status = codec.decode_status((await _read(reader))[1])
        assert status.code == codec.STATUS_ACCESS_DENIED and status.error_name == "OBSERVER"
        assert robot.T_scanner_robot is None  # nothing changed
        writer.write(codec.encode("STRING", "CMD_2", codec.encode_string("TARGETING")))
        await _read(reader)
        h, body = await _read(reader)
        assert h.device == "TARGETING"
        assert codec.decode_status(body).code == codec.STATUS_ACCESS_DENIED
        writer.write(codec.encode("STRING", "RETRACT_NEEDLE", codec.encode_string("")))
        assert codec.decode_status((await _read(reader))[1]).error_name == "OBSERVER"
        writer.write(codec.encode("STRING", "CURRENT_STATUS", codec.encode_string("")))
        assert (await _read(reader))[0].device == "UNDEFINED"  # queries are served
        writer.write(codec.encode("STRING", "CMD_3", codec.encode_string("STOP")))
        await _read(reader)
        assert codec.decode_status((await _read(reader))[1]).code == codec.STATUS_OK
        assert robot.stops == ["STOP"]
        writer.close()
    finally:
        await srv.stop()


@pytest.mark.asyncio
async def test_a_flood_of_connections_is_accepted_a_few_at_a_time(
    limited: tuple[IgtlServer, FakeRobot],
) -> None:
    """Each connection costs the control loop an accept, a stream and a refusal: a flood
    taken in one round of the loop held it for tens of ms (the listen queue bounds how
    many one callback takes)."""
    srv, _ = limited
    flood = []
    for _ in range(200):
        s = socket.socket()
        s.setblocking(False)
        s.connect_ex(("127.0.0.1", srv.port))
        flood.append(s)
    # The kernel completes the handshakes meanwhile: as many as the listen queue holds wait
    # to be accepted when the loop next looks.
    time.sleep(0.3)  # noqa: ASYNC251 - the loop held on purpose
    loop = asyncio.get_running_loop()
    per_round: list[int] = []
    seen = [srv.refused]

    def probe() -> None:  # once every round of the loop
        per_round.append(srv.refused - seen[0])
        seen[0] = srv.refused
        if loop.time() < until:
            loop.call_soon(probe)

    until = loop.time() + 3.0
    loop.call_soon(probe)
    await asyncio.sleep(3.2)
    for s in flood:
        s.close()
    assert srv.refused >= 16  # the flood was taken, and refused
    # A few dozen at most in any one round (asyncio's own backlog, 100, took 96-99 at once).
    assert max(per_round) <= 32, sorted(per_round)[-5:]
