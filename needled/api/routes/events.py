"""Server-sent events: everything published on the daemon's event bus, as it happens.

Browsers' EventSource cannot send headers, so the token may also come as ``?token=``; request
logs record paths only, never query strings.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse

from needled.api.auth import authenticate_request
from needled.api.schemas import errors
from needled.events import Event, Subscription

router = APIRouter(prefix="/api/v1", tags=["events"])

KEEPALIVE_S = 15.0


def _jsonable(payload: Any) -> Any:
    if dataclasses.is_dataclass(payload) and not isinstance(payload, type):
        return dataclasses.asdict(payload)
    if hasattr(payload, "model_dump"):
        return payload.model_dump(mode="json")
    return payload


def encode_sse(event: Event[Any]) -> bytes:
    data = json.dumps(
        {"topic": event.topic, "payload": _jsonable(event.payload)},
        separators=(",", ":"),
        default=str,
    )
    return f"event: {event.topic}\ndata: {data}\n\n".encode()


@router.get("/events", responses=errors(401))
async def events(
    request: Request,
    topic: str = Query("", pattern=r"^[a-z0-9_.]*$", max_length=64),
    token: str | None = Query(None, max_length=256),
) -> StreamingResponse:
    """SSE stream of bus events under ``topic`` (all when empty). Needs any valid token."""
    authenticate_request(request, token)
    bus = request.app.state.ctx.bus
    sub = bus.subscribe(topic, maxsize=512)
    # The server closes these when it stops (ApiServer.stop): each stream then ends itself,
    # instead of being cancelled mid-response after the server's grace period.
    streams: set[Subscription] = request.app.state.streams
    streams.add(sub)

    async def stream() -> AsyncIterator[bytes]:
        try:
            yield b": connected\n\n"
            while True:
                try:
                    event = await asyncio.wait_for(sub.next_or_none(), KEEPALIVE_S)
                except TimeoutError:
                    yield b": keepalive\n\n"
                    continue
                if event is None:
                    yield b": daemon stopping\n\n"
                    return
                yield encode_sse(event)
        finally:
            streams.discard(sub)
            sub.close()

    return StreamingResponse(
        stream(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
    )
