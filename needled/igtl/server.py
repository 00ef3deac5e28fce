"""OpenIGTLink server following the BRP robot convention used with 3D Slicer.

Per connection, messages are handled strictly in arrival order, so a burst of commands is
answered in full and in order: every ``CMD_<id>`` STRING gets its ``ACK_<id>`` at once, then a
``CURRENT_STATUS`` STATUS when the request has been handled. ``CLB_<id>`` and ``TGT_<id>``
TRANSFORMs are echoed as ``ACK_<id>``; a target is answered with ``REACHABLE_TARGET`` and a
STATUS. ``CURRENT_POSITION`` is sent on request (GET_TRANS) and pushed on change.

OpenIGTLink carries no credentials: the server binds to loopback by default and its peers get
the planner role. They may register, target and STOP, never approve a move: that stays with
the clinician at the panel.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from needled.igtl import codec

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Reply:
    """What a handler says: OpenIGTLink status code, short error name and a message."""

    code: int = codec.STATUS_OK
    error_name: str = ""
    message: str = ""

    @property
    def ok(self) -> bool:
        return self.code == codec.STATUS_OK


class BrpHandler(Protocol):
    async def command(self, workphase: str, peer: str = "") -> Reply: ...

    async def registration(self, T_scanner_robot_mm: np.ndarray) -> Reply: ...

    async def target(self, T_scanner_target_mm: np.ndarray) -> tuple[np.ndarray | None, Reply]:
        """The reachable needle pose (scanner frame) for a target pose, and the status."""
        ...

    def current_position(self) -> np.ndarray | None:
        """The needle pose now (scanner frame when registered, else robot frame)."""
        ...


def _address(peer: object) -> str:
    """``host:port`` of a socket's peer name (a tuple for IP), for the journal."""
    if isinstance(peer, tuple) and len(peer) >= 2:
        return f"{peer[0]}:{peer[1]}"
    return str(peer or "")


class IgtlServer:
    name = "igtl"

    def __init__(self, handler: BrpHandler, host: str = "127.0.0.1", port: int = 18944) -> None:
        self._handler = handler
        self.host = host
        self.port = port
        self._server: asyncio.Server | None = None
        self._clients: set[asyncio.StreamWriter] = set()
        self._conn_tasks: set[asyncio.Task[None]] = set()
        self.messages_in = 0
        self.errors = 0

    async def start(self) -> None:
        try:
            self._server = await asyncio.start_server(self._serve, self.host, self.port)
        except OSError as exc:
            msg = f"OpenIGTLink cannot listen on {self.host}:{self.port}: {exc}"
            raise RuntimeError(msg) from exc
        self.port = self._server.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        if self._server is None:
            return
        self._server.close()
        for w in list(self._clients):
            w.close()
        for t in list(self._conn_tasks):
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
    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._conn_tasks.add(task)
        self._clients.add(writer)
        peer = writer.get_extra_info("peername")
        log.info("OpenIGTLink client connected", extra={"peer": str(peer)})
        try:
            while True:
                try:
                    raw = await reader.readexactly(codec.HEADER_SIZE)
                except asyncio.IncompleteReadError:
                    return
                try:
                    header = codec.decode_header(raw)
                except codec.CodecError as exc:
                    # The stream has lost its framing: there is no safe way to resync.
                    self.errors += 1
                    self._send(
                        writer,
                        "STATUS",
                        "CURRENT_STATUS",
                        codec.encode_status(codec.STATUS_UNKNOWN_ERROR, "BAD_HEADER", str(exc)),
                    )
                    return
                body = await reader.readexactly(header.body_size)
                self.messages_in += 1
                await self._dispatch(writer, header, body)
                await writer.drain()
        except (ConnectionError, asyncio.IncompleteReadError):
            return
        finally:
            self._clients.discard(writer)
            self._conn_tasks.discard(task)
            writer.close()
            log.info("OpenIGTLink client left", extra={"peer": str(peer)})

    def _send(self, writer: asyncio.StreamWriter, mtype: str, device: str, content: bytes) -> None:
        writer.write(codec.encode(mtype, device, content))

    def _status(self, writer: asyncio.StreamWriter, reply: Reply) -> None:
        self._send(
            writer,
            "STATUS",
            "CURRENT_STATUS",
            codec.encode_status(reply.code, reply.error_name, reply.message),
        )

    async def _dispatch(
        self, writer: asyncio.StreamWriter, header: codec.Header, body: bytes
    ) -> None:
        if codec.crc64(body) != header.crc:
            self.errors += 1
            self._status(
                writer,
                Reply(
                    codec.STATUS_CHECKSUM_ERROR,
                    "CRC",
                    f"{header.type} {header.device}: CRC mismatch, ignored",
                ),
            )
            return
        try:
            content = codec.content_of(header, body)
            await self._handle(writer, header.type, header.device, content)
        except codec.CodecError as exc:
            self.errors += 1
            self._status(writer, Reply(codec.STATUS_CONFIG_ERROR, "BAD_MESSAGE", str(exc)))
        except Exception as exc:
            # A handler bug must not cost the peer its connection or its answer.
            self.errors += 1
            log.exception("OpenIGTLink handler failed", extra={"type": header.type})
            self._status(writer, Reply(codec.STATUS_UNKNOWN_ERROR, "INTERNAL", repr(exc)))

    async def _handle(
        self, writer: asyncio.StreamWriter, mtype: str, device: str, content: bytes
    ) -> None:
        prefix, _, ident = device.partition("_")
        if mtype == "STRING" and prefix == "CMD" and ident:
            text = codec.decode_string(content)
            self._send(writer, "STRING", f"ACK_{ident}", codec.encode_string(text))
            peer = writer.get_extra_info("peername")
            self._status(writer, await self._handler.command(text.strip().upper(), _address(peer)))
        elif mtype == "TRANSFORM" and prefix in ("CLB", "TGT") and ident:
            matrix = codec.decode_transform(content)
            self._send(writer, "TRANSFORM", f"ACK_{ident}", content)
            if prefix == "CLB":
                self._status(writer, await self._handler.registration(matrix))
            else:
                pose, reply = await self._handler.target(matrix)
                if pose is not None:
                    self._send(
                        writer, "TRANSFORM", "REACHABLE_TARGET", codec.encode_transform(pose)
                    )
                self._status(writer, reply)
        elif mtype == "GET_TRANS":  # GET_TRANSFORM, as the 12-byte type field spells it
            self._send_position(writer)
        else:
            self._status(
                writer,
                Reply(
                    codec.STATUS_UNKNOWN_INSTRUCTION,
                    "UNKNOWN",
                    f"{mtype} {device!r} is not part of the BRP convention",
                ),
            )

    def _send_position(self, writer: asyncio.StreamWriter) -> None:
        pose = self._handler.current_position()
        if pose is None:
            self._status(
                writer,
                Reply(
                    codec.STATUS_NOT_READY,
                    "NO_POSITION",
                    "needle position unknown until calibrated",
                ),
            )
        else:
            self._send(writer, "TRANSFORM", "CURRENT_POSITION", codec.encode_transform(pose))

    def push_position(self) -> None:
        """Send CURRENT_POSITION to every client (call when the pose changes)."""
        for writer in list(self._clients):
            if not writer.is_closing():
                self._send_position(writer)
