"""The API's front door, as plain ASGI (no per-request task or stream pair, as Starlette's
``BaseHTTPMiddleware`` costs): every request logged once, an unhandled exception answered
as a 500 with an id, and at most ``limit`` ordinary requests handled at once.

Why the limit: the daemon's one event loop serves the API, and each await a request makes
waits a round of every other request's callbacks in flight. Ordinary requests beyond the
limit queue at the gate, outside the loop's rounds; STOP and the long-lived streams pass it
at once. Measured (``needled bench abuse``, 50 unpaced clients, 2 cores): against no limit,
loop lag p99 45-51 ms instead of 67-72 and 16 % more requests served; STOP p99 ~100 ms
either way, a difference within the noise of 20 STOPs.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
import uuid
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

log = logging.getLogger("needled.api")

# Never queued: STOP, and the streams that stay open for as long as a client watches.
UNGATED = frozenset({"/api/v1/stop", "/api/v1/events", "/api/v1/camera/stream.mjpeg"})


class RequestGate:
    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self._slots = asyncio.Semaphore(limit)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = {"code": 500, "started": False}

        async def tracked(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"], status["started"] = int(message["status"]), True
            await send(message)

        try:
            if scope["path"] in UNGATED:
                await self.app(scope, receive, tracked)
            else:
                async with self._slots:
                    await self.app(scope, receive, tracked)
        except Exception:
            error_id = uuid.uuid4().hex[:12]
            log.exception(
                "request failed",
                extra={"method": scope["method"], "path": scope["path"], "error_id": error_id},
            )
            if not status["started"]:
                await _internal_error(send, error_id)
            status["code"] = 500
        # Served requests at DEBUG (an open panel polls: ~7,200 INFO lines an hour); a
        # refused one at INFO: someone tried something. Commands are journaled anyway.
        code = int(status["code"])
        log.log(
            logging.DEBUG if code < 400 else logging.INFO,
            "request",
            extra={
                "method": scope["method"],
                "path": scope["path"],
                "status": code,
                "duration_ms": round((time.perf_counter() - start) * 1000.0, 2),
            },
        )


async def _internal_error(send: Send, error_id: str) -> None:
    body = json.dumps({"detail": "internal error", "error_id": error_id}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": 500,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})
