"""The journal, readable and exportable (NDJSON) by any authenticated role."""

from __future__ import annotations

import json
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response, StreamingResponse

from needled.api.auth import Planner
from needled.api.loops import ControlRoute, any_loop
from needled.api.schemas import ApiModel, errors

router = APIRouter(prefix="/api/v1/journal", tags=["journal"], route_class=ControlRoute)


class JournalRecord(ApiModel):
    id: int
    time_unix_s: float
    kind: str
    source: str
    payload: dict[str, Any]


class JournalPage(ApiModel):
    records: list[JournalRecord]
    # Pass as ``after_id`` to get the next page; null when this page was the last.
    next_after_id: int | None


@router.get("", response_model=JournalPage, responses=errors(401))
@any_loop
async def query(
    request: Request,
    _: Planner,
    since_unix_s: float | None = Query(None, ge=0, allow_inf_nan=False),
    until_unix_s: float | None = Query(None, ge=0, allow_inf_nan=False),
    kind: str | None = Query(None, pattern=r"^[a-z][a-z0-9_.]*$", max_length=64),
    # SQLite's rowid is a signed 64-bit integer: beyond it is no record, and no query.
    after_id: int = Query(0, ge=0, le=2**63 - 1),
    limit: int = Query(200, ge=1, le=1000),
) -> Response:
    # A JournalPage, built as JSON on the journal's reader thread from the stored payloads:
    # decoded there, then validated into models and encoded again on the event loop, a page
    # of 50 cost 0.55-0.72 ms, most of it the loop's. The model above is its schema.
    body = await request.app.state.ctx.journal.query_page_json(
        since_unix_s=since_unix_s,
        until_unix_s=until_unix_s,
        kind=kind,
        after_id=after_id,
        limit=limit,
    )
    return Response(content=body, media_type="application/json")


@router.get(
    "/export",
    response_class=StreamingResponse,
    responses={
        **errors(401),
        200: {
            "description": "every record, oldest first: one JSON JournalRecord per line",
            "content": {
                "application/x-ndjson": {
                    "schema": {"$ref": "#/components/schemas/JournalRecord"},
                    "example": '{"id":1,"time_unix_s":1765000000.0,"kind":"daemon.start",'
                    '"source":"daemon","payload":{}}\n',
                }
            },
        },
    },
)
@any_loop
async def export(
    request: Request,
    _: Planner,
) -> StreamingResponse:
    """Every record, one JSON object per line, streamed in pages so memory stays flat."""
    journal = request.app.state.ctx.journal

    async def lines() -> AsyncIterator[bytes]:
        after = 0
        while True:
            rows = await journal.query(after_id=after, limit=1000)
            if not rows:
                return
            for r in rows:
                yield (json.dumps(r.as_dict(), separators=(",", ":")) + "\n").encode()
            after = rows[-1].id

    return StreamingResponse(
        lines(),
        media_type="application/x-ndjson",
        headers={"Content-Disposition": "attachment; filename=needled-journal.ndjson"},
    )
