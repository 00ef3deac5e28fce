"""Server-sent events: everything published on the daemon's event bus, as it happens.

Browsers' EventSource cannot send headers, so the token may also come as ``?token=``; request
logs record paths only, never query strings.

Every event carries an ``id:`` (``<bus>-<seq>``). A client that reconnects with
``Last-Event-ID`` (EventSource does so by itself) is first given the events it missed, from
the bus's recent history, then the live stream, with none twice; when they can no longer be
given (too long away, or the daemon restarted) it gets a ``resync`` event instead and must
read the state afresh.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import StreamingResponse

from needled.api.auth import authenticate_request
from needled.api.loops import ControlRoute, any_loop, in_control
from needled.api.schemas import errors
from needled.events import Event, EventBus, Subscription

router = APIRouter(prefix="/api/v1", tags=["events"], route_class=ControlRoute)

KEEPALIVE_S = 15.0


def _jsonable(payload: Any) -> Any:
    if dataclasses.is_dataclass(payload) and not isinstance(payload, type):
        return dataclasses.asdict(payload)
    if hasattr(payload, "model_dump"):
        return payload.model_dump(mode="json")
    return payload


def encode_sse(event: Event[Any], boot: str) -> bytes:
    data = json.dumps(
        {"topic": event.topic, "payload": _jsonable(event.payload)},
        separators=(",", ":"),
        default=str,
    )
    return f"id: {boot}-{event.seq}\nevent: {event.topic}\ndata: {data}\n\n".encode()


def _resume_from(last_event_id: str | None, bus: EventBus) -> int | None:
    """The seq to resume after, or None (no id, another bus's, or not one it has issued)."""
    if not last_event_id:
        return None
    boot, _, seq = last_event_id.strip().rpartition("-")
    if boot != bus.boot or not seq.isdigit() or int(seq) > bus.published_total:
        return None
    return int(seq)


@router.get("/events", responses=errors(401))
@any_loop
async def events(
    request: Request,
    topic: str = Query("", pattern=r"^[a-z0-9_.]*$", max_length=64),
    token: str | None = Query(None, max_length=256),
    last_event_id: str | None = Header(None, max_length=64),
) -> StreamingResponse:
    """SSE stream of bus events under ``topic`` (all when empty), resumed after
    ``Last-Event-ID`` when given. Needs any valid token."""
    authenticate_request(request, token)
    bus = request.app.state.ctx.bus
    reader = asyncio.get_running_loop()

    def open_stream() -> tuple[Subscription, int | None, list[Event[Any]] | None]:
        # On the control loop, where the bus publishes; the stream is read on this one.
        # Subscribed before the history is read: nothing published in between is lost, and
        # what both hold is sent once (by seq).
        sub = bus.subscribe(topic, maxsize=512, loop=reader)
        after = _resume_from(last_event_id, bus)
        return sub, after, None if after is None else bus.since(topic, after)

    sub, after, missed = await in_control(open_stream)
    # The server closes these when it stops (ApiServer.stop): each stream then ends itself,
    # instead of being cancelled mid-response after the server's grace period.
    streams: set[Subscription] = request.app.state.streams
    streams.add(sub)

    async def stream() -> AsyncIterator[bytes]:
        try:
            # Reconnect after 2 s (EventSource's own default is browser-dependent).
            yield b"retry: 2000\n: connected\n\n"
            sent = after or 0
            if last_event_id and missed is None:
                reason = "daemon restarted" if after is None else "events no longer held"
                body = json.dumps({"topic": "resync", "payload": {"reason": reason}})
                yield f"event: resync\ndata: {body}\n\n".encode()
            for old in missed or ():
                sent = old.seq
                yield encode_sse(old, bus.boot)
            while True:
                try:
                    event = await asyncio.wait_for(sub.next_or_none(), KEEPALIVE_S)
                except TimeoutError:
                    yield b": keepalive\n\n"
                    continue
                if event is None:
                    yield b": daemon stopping\n\n"
                    return
                if event.seq > sent:
                    yield encode_sse(event, bus.boot)
        finally:
            streams.discard(sub)
            sub.close()

    return StreamingResponse(
        stream(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
    )
