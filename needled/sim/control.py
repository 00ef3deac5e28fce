"""The simulator's control channel: truth and fault injection, which no hardware has.

JSON lines over a loopback TCP connection: one request ``{"op": ..., ...}`` per line, one
reply per request, ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``. The daemon
forwards /api/v1/sim/* here; tests and benches read the simulator's truth here, never by
reaching into its objects. The port is in the simulator's ``sim.json``
(:class:`~needled.sim.paths.SimPaths`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import Awaitable, Callable
from typing import Any

log = logging.getLogger("needled.sim")

Handler = Callable[[dict[str, Any]], Awaitable[dict[str, Any]]]
# A request line longer than this is refused (the channel carries small JSON objects).
MAX_LINE_BYTES = 64 * 1024


class SimError(Exception):
    """The simulator refused a request (bad arguments) or cannot be reached."""


class ControlServer:
    """Serves requests to ``handlers[op]``; counts the clients connected right now."""

    def __init__(self, handlers: dict[str, Handler], host: str = "127.0.0.1") -> None:
        self._handlers = handlers
        self._host = host
        self._server: asyncio.Server | None = None
        self.clients = 0
        self.port = 0
        self._writers: set[asyncio.StreamWriter] = set()

    async def start(self, port: int = 0) -> None:
        self._server = await asyncio.start_server(
            self._serve, self._host, port, limit=MAX_LINE_BYTES
        )
        self.port = self._server.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            for w in list(self._writers):  # each client's serve loop ends on EOF
                w.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 1.0)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.clients += 1
        self._writers.add(writer)
        try:
            while line := await reader.readline():
                reply = await self._answer(line)
                writer.write(json.dumps(reply).encode() + b"\n")
                await writer.drain()
        except (ConnectionError, asyncio.LimitOverrunError, ValueError, asyncio.CancelledError):
            pass  # a client that vanished or sent a line too long, or the world stopping
        finally:
            self.clients -= 1
            self._writers.discard(writer)
            writer.close()

    async def _answer(self, line: bytes) -> dict[str, Any]:
        try:
            req = json.loads(line)
            if not isinstance(req, dict) or not isinstance(req.get("op"), str):
                raise SimError('a request is a JSON object with a string "op"')
            handler = self._handlers.get(req["op"])
            if handler is None:
                raise SimError(f"unknown op {req['op']!r}")
            return {"ok": True, **await handler(req)}
        except SimError as exc:
            return {"ok": False, "error": str(exc)}
        except json.JSONDecodeError as exc:
            return {"ok": False, "error": f"not JSON: {exc}"}
        except Exception as exc:  # a handler bug answers, never kills the channel
            log.exception("sim control request failed")
            return {"ok": False, "error": f"simulator error: {exc!r}"}


class SimClient:
    """One connection to a simulator's control channel; requests are serialised."""

    def __init__(self, host: str, port: int, timeout_s: float = 5.0) -> None:
        self.host, self.port = host, port
        self._timeout_s = timeout_s
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._lock = asyncio.Lock()

    async def connect(self) -> None:
        self._reader, self._writer = await asyncio.wait_for(
            asyncio.open_connection(self.host, self.port, limit=4 * MAX_LINE_BYTES),
            self._timeout_s,
        )

    def _drop(self) -> None:
        """Forget this connection at once (no wait): the next request opens a new one."""
        if self._writer is not None:
            self._writer.close()
        self._reader = self._writer = None

    async def close(self) -> None:
        writer = self._writer
        self._drop()
        if writer is not None:
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    async def request(self, op: str, **args: Any) -> dict[str, Any]:
        """The reply's fields; SimError with the simulator's reason when it refuses."""
        async with self._lock:
            try:
                if self._writer is None:
                    await self.connect()
                assert self._reader is not None and self._writer is not None
                self._writer.write(json.dumps({"op": op, **args}).encode() + b"\n")
                await self._writer.drain()
                line = await asyncio.wait_for(self._reader.readline(), self._timeout_s)
            except (OSError, TimeoutError) as exc:
                await self.close()
                raise SimError(f"simulator not reachable: {exc!r}") from exc
            except asyncio.CancelledError:
                # Cancelled between the request and its reply: the reply still comes, and
                # the next request would read it as its own (a bench's cancelled poller
                # once handed "truth" to "markers_at_counts"). A new connection instead.
                self._drop()
                raise
            if not line:
                await self.close()
                raise SimError("simulator closed the control channel")
        reply: dict[str, Any] = json.loads(line)
        if not reply.pop("ok", False):
            raise SimError(str(reply.get("error", "refused")))
        return reply

    # Typed helpers for the common requests.
    async def truth(self) -> dict[str, Any]:
        return await self.request("truth")

    async def joints(self) -> dict[str, float]:
        """True joint values (m, rad)."""
        return {k: float(v) for k, v in (await self.truth())["joints_si"].items()}

    async def fault(self, kind: str, **args: Any) -> dict[str, Any]:
        return await self.request("fault", kind=kind, **args)
