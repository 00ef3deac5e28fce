"""The API's listening socket: connections it accepts send small writes at once."""

from __future__ import annotations

import asyncio
import socket
from types import SimpleNamespace
from typing import Any

import pytest

from needled.api.server import ApiServer, listening_socket
from needled.supervisor import Supervisor


class _Ok:
    """The smallest app ApiServer serves (it closes ``state.streams`` when it stops)."""

    state = SimpleNamespace(streams=set())

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"{}"})


def test_the_listener_is_tcp_so_asyncio_disables_nagle_on_what_it_accepts() -> None:
    # asyncio sets TCP_NODELAY only on sockets whose proto is IPPROTO_TCP; a listener with
    # proto 0 (socket.create_server's) made each kept-alive request wait a delayed ACK.
    with listening_socket("127.0.0.1", 0) as s:
        assert s.proto == socket.IPPROTO_TCP
        assert s.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1


@pytest.mark.asyncio
async def test_accepted_connections_have_nodelay() -> None:
    faults: list[tuple[str, str]] = []
    server = ApiServer(_Ok(), "127.0.0.1", 0, Supervisor(lambda a, b: faults.append((a, b))))
    await server.start()
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        writer.write(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
        await writer.drain()
        assert (await reader.readuntil(b"{}")).startswith(b"HTTP/1.1 200")
        assert server._server is not None
        accepted = [
            c.transport.get_extra_info("socket") for c in server._server.server_state.connections
        ]
        assert accepted and all(
            s.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1 for s in accepted
        )
        writer.close()
    finally:
        await server.stop()
    assert faults == []
