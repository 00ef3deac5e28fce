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
import ipaddress
import logging
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from needled.igtl import codec
from needled.igtl.settings import IgtlConfig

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
    async def command(self, workphase: str, peer: str = "", role: str = "planner") -> Reply: ...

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


# What an observer may send: queries, and STOP (anyone who can see the robot may stop it).
OBSERVER_COMMANDS = {"STOP", "EMERGENCY"}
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


class IgtlServer:
    name = "igtl"

    def __init__(
        self,
        handler: BrpHandler,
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
                    self._send(
                        writer,
                        "STATUS",
                        "CURRENT_STATUS",
                        codec.encode_status(codec.STATUS_UNKNOWN_ERROR, "BAD_HEADER", str(exc)),
                    )
                    return
                body = await asyncio.wait_for(reader.readexactly(header.body_size), timeout_s)
                self.messages_in += 1
                await self._dispatch(writer, header, body, role)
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
        self, writer: asyncio.StreamWriter, header: codec.Header, body: bytes, role: str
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
            await self._handle(writer, header.type, header.device, content, role)
        except codec.CodecError as exc:
            self.errors += 1
            self._status(writer, Reply(codec.STATUS_CONFIG_ERROR, "BAD_MESSAGE", str(exc)))
        except Exception as exc:
            # A handler bug must not cost the peer its connection or its answer.
            self.errors += 1
            log.exception("OpenIGTLink handler failed", extra={"type": header.type})
            self._status(writer, Reply(codec.STATUS_UNKNOWN_ERROR, "INTERNAL", repr(exc)))

    async def _handle(
        self, writer: asyncio.StreamWriter, mtype: str, device: str, content: bytes, role: str
    ) -> None:
        prefix, _, ident = device.partition("_")
        if mtype == "STRING" and prefix == "CMD" and ident:
            text = codec.decode_string(content)
            self._send(writer, "STRING", f"ACK_{ident}", codec.encode_string(text))
            phase = text.strip().upper()
            if role == "observer" and phase not in OBSERVER_COMMANDS:
                self._status(writer, _observer_refusal(f"CMD {phase}"))
                return
            peer = _address(writer.get_extra_info("peername"))
            self._status(writer, await self._handler.command(phase, peer, role))
        elif mtype == "TRANSFORM" and prefix in ("CLB", "TGT") and ident:
            matrix = codec.decode_transform(content)
            self._send(writer, "TRANSFORM", f"ACK_{ident}", content)
            if role == "observer":
                self._status(writer, _observer_refusal(prefix))
                return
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


def _observer_refusal(what: str) -> Reply:
    return Reply(
        codec.STATUS_ACCESS_DENIED,
        "OBSERVER",
        f"{what}: this peer's role is observer ([igtl] peers): queries and STOP only",
    )
