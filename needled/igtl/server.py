"""OpenIGTLink server: connections, framing, checksums and who may connect; what the
messages mean is the handler's (the BRP convention, needled/igtl/brp.py).

Per connection, messages are handled strictly in arrival order, so a burst of commands is
answered in full and in order. What the handler pushes unasked (state changes, positions
during motion) goes to every client between those answers, a whole message at a time; a
client that does not read has its pushes dropped (counted) rather than buffered without end.

OpenIGTLink carries no credentials: the server binds to loopback by default and its peers get
the planner role. They may register, target and STOP, never approve a move: that stays with
the clinician at the panel.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
import socket
import time
from collections.abc import AsyncIterator
from typing import Protocol

from needled.igtl import codec
from needled.igtl.brp import Out, Peer, Send, status
from needled.igtl.settings import IgtlConfig

log = logging.getLogger(__name__)


class Handler(Protocol):
    async def handle(
        self, mtype: str, device: str, content: bytes, peer: Peer, send: Send
    ) -> list[Out]:
        """The answers to one intact message, in order: any sent at once through ``send``,
        then those returned."""
        ...

    def pushes(self) -> AsyncIterator[list[Out]]:
        """Messages for every client, as they arise."""
        ...


def _address(peer: object) -> str:
    """``host:port`` of a socket's peer name (a tuple for IP), for the journal."""
    if isinstance(peer, tuple) and len(peer) >= 2:
        return f"{peer[0]}:{peer[1]}"
    return str(peer or "")


REFUSAL_LOG_EVERY_S = 10.0  # refused connections are counted, logged at most this often


def peer_role(address: str, cfg: IgtlConfig) -> str | None:
    """The role a peer at ``address`` gets: loopback's, a configured network's (the first
    that holds it), or None (refused)."""
    try:
        ip = ipaddress.ip_address(address.split("%", 1)[0])
    except ValueError:
        return None  # not an IP peer (a unix socket is not served)
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    if ip.is_loopback:
        return cfg.loopback_role
    for peer in cfg.peers:
        if ip in ipaddress.ip_network(peer.network):
            return peer.role
    return None


# The listen queue, and so (asyncio) how many connections one callback of the control loop
# accepts: a flood of 1,100 connections at asyncio's 100 made callbacks of 10-35 ms, each
# connection accepted, given a stream and refused in turn. Slicer and a planner need a few.
# needled bench abuse, 15 s phases, flood, two runs each: loop lag max 6.4 and 6.8 ms at 16
# against 35.1 and 21.4 ms at 100 (p99 3.5-4.3 ms in all four).
LISTEN_BACKLOG = 16


class IgtlServer:
    name = "igtl"

    def __init__(
        self,
        handler: Handler,
        host: str = "127.0.0.1",
        port: int = 18944,
        cfg: IgtlConfig | None = None,
    ) -> None:
        self._handler = handler
        self.cfg = cfg or IgtlConfig()
        self.host = host
        self.port = port
        self._server: asyncio.Server | None = None
        self._clients: set[asyncio.StreamWriter] = set()
        self._conn_tasks: set[asyncio.Task[None]] = set()
        self.messages_in = 0
        self.errors = 0
        self.refused = 0  # connections closed at once: over the limit, or not allowed
        self.timed_out = 0  # connections closed for a message that stopped half-way
        self._refusal_logged_s = -REFUSAL_LOG_EVERY_S
        self.pushes_dropped = 0  # pushes not sent to a client that was not reading
        self._push_task: asyncio.Task[None] | None = None

    async def start(self) -> None:
        try:
            self._server = await asyncio.start_server(
                self._serve, self.host, self.port, backlog=LISTEN_BACKLOG
            )
        except OSError as exc:
            msg = f"OpenIGTLink cannot listen on {self.host}:{self.port}: {exc}"
            raise RuntimeError(msg) from exc
        self.port = self._server.sockets[0].getsockname()[1]
        self._push_task = asyncio.create_task(self._push_loop(), name="igtl.pushes")

    async def stop(self) -> None:
        if self._server is None:
            return
        if self._push_task is not None:
            self._push_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._push_task
            self._push_task = None
        self._server.close()
        for w in list(self._clients):
            w.close()
        # Closed, each connection's task ends on its own; cancelled only if it does not.
        if self._conn_tasks:
            _done, stuck = await asyncio.wait(list(self._conn_tasks), timeout=1.0)
            for t in stuck:
                t.cancel()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self._server.wait_closed(), 2.0)
        self._server = None

    def health(self) -> dict[str, object]:
        return {
            "ok": self._server is not None,
            "detail": f"{len(self._clients)} client(s) on {self.host}:{self.port}",
        }

    # ----------------------------------------------------------------- connections
    def _refuse(self, writer: asyncio.StreamWriter, peer: object, why: str) -> None:
        """Close a connection at once (its descriptor back before it costs anything),
        counted, and logged at most every REFUSAL_LOG_EVERY_S: a flood of them must not
        become a flood of log lines."""
        self.refused += 1
        writer.close()
        now = time.monotonic()
        if now - self._refusal_logged_s >= REFUSAL_LOG_EVERY_S:
            self._refusal_logged_s = now
            log.warning(
                "OpenIGTLink connection refused",
                extra={"peer": str(peer), "why": why, "refused_total": self.refused},
            )

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        role = peer_role(str(peer[0]) if isinstance(peer, tuple) else "", self.cfg)
        if role is None:
            self._refuse(writer, peer, "address not in [igtl] peers")
            return
        if len(self._clients) >= self.cfg.max_connections:
            self._refuse(writer, peer, f"{self.cfg.max_connections} connections already")
            return
        task = asyncio.current_task()
        assert task is not None
        self._conn_tasks.add(task)
        self._clients.add(writer)
        who = Peer(_address(peer), role)
        sock = writer.get_extra_info("socket")
        if sock is not None:
            # The kernel's share of a client's unread pushes is bounded too (Linux doubles
            # it): a deaf client costs a fixed amount, however long it stays connected.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.cfg.max_push_backlog_bytes)
        log.info("OpenIGTLink client connected", extra={"peer": str(peer), "role": role})
        timeout_s = self.cfg.message_timeout_s
        try:
            while True:
                try:
                    # A peer may stay silent between messages as long as it likes (Slicer
                    # does); a message, once begun, must arrive whole within the timeout.
                    first = await reader.readexactly(1)
                    raw = first + await asyncio.wait_for(
                        reader.readexactly(codec.HEADER_SIZE - 1), timeout_s
                    )
                except asyncio.IncompleteReadError:
                    return
                try:
                    header = codec.decode_header(raw, self.cfg.max_body_bytes)
                except codec.CodecError as exc:
                    # The stream has lost its framing: there is no safe way to resync.
                    self.errors += 1
                    self._write(
                        writer,
                        [
                            status(
                                "CURRENT_STATUS", codec.STATUS_UNKNOWN_ERROR, "BAD_HEADER", str(exc)
                            )
                        ],
                    )
                    return
                body = await asyncio.wait_for(reader.readexactly(header.body_size), timeout_s)
                self.messages_in += 1
                self._write(writer, await self._dispatch(writer, header, body, who))
                await writer.drain()
        except TimeoutError:
            self.timed_out += 1
            log.warning(
                "OpenIGTLink message incomplete: connection closed",
                extra={"peer": str(peer), "timeout_s": timeout_s},
            )
        except (ConnectionError, asyncio.IncompleteReadError):
            return
        finally:
            self._clients.discard(writer)
            self._conn_tasks.discard(task)
            writer.close()
            log.info("OpenIGTLink client left", extra={"peer": str(peer)})

    def _write(self, writer: asyncio.StreamWriter, messages: list[Out]) -> None:
        for m in messages:
            writer.write(codec.encode(m.type, m.device, m.content))

    async def _dispatch(
        self, writer: asyncio.StreamWriter, header: codec.Header, body: bytes, peer: Peer
    ) -> list[Out]:
        if codec.crc64(body) != header.crc:
            self.errors += 1
            return [
                status(
                    "CURRENT_STATUS",
                    codec.STATUS_CHECKSUM_ERROR,
                    "CRC",
                    f"{header.type} {header.device}: CRC mismatch, ignored",
                )
            ]
        try:
            content = codec.content_of(header, body)
            return await self._handler.handle(
                header.type, header.device, content, peer, lambda m: self._write(writer, m)
            )
        except codec.CodecError as exc:
            self.errors += 1
            return [status("CURRENT_STATUS", codec.STATUS_CONFIG_ERROR, "BAD_MESSAGE", str(exc))]
        except Exception as exc:
            # A handler bug must not cost the peer its connection or its answer.
            self.errors += 1
            log.exception("OpenIGTLink handler failed", extra={"type": header.type})
            return [status("CURRENT_STATUS", codec.STATUS_UNKNOWN_ERROR, "INTERNAL", repr(exc))]

    # ----------------------------------------------------------------- pushes
    async def _push_loop(self) -> None:
        try:
            async for messages in self._handler.pushes():
                self.broadcast(messages)
        except asyncio.CancelledError:
            raise
        except Exception:
            # Pushes are a courtesy to Slicer: their failure must not cost the requests.
            log.exception("OpenIGTLink pushes ended")

    def broadcast(self, messages: list[Out]) -> None:
        """Send to every client; one whose unread bytes pass ``max_push_backlog_bytes``
        misses these (it is not reading: buffering for it would grow without end)."""
        limit = self.cfg.max_push_backlog_bytes
        for writer in list(self._clients):
            if writer.is_closing():
                continue
            if writer.transport.get_write_buffer_size() > limit:
                self.pushes_dropped += len(messages)
                continue
            self._write(writer, messages)
