"""The camera's annotated image (markers, names, distances) for the clinician panel."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import Response, StreamingResponse

from needled.api.auth import Planner, authenticate_request
from needled.api.loops import ControlRoute, any_loop
from needled.api.schemas import errors

router = APIRouter(prefix="/api/v1/camera", tags=["camera"], route_class=ControlRoute)

BOUNDARY = "needled-frame"


def _pipeline(request: Request) -> object:
    vision = request.app.state.ctx.vision
    if vision is None or vision.pipeline is None:
        raise HTTPException(409, "vision is disabled in this configuration")
    return vision.pipeline


@router.get("/frame.jpg", response_class=Response, responses=errors(401, 409, 503))
@any_loop
async def frame(request: Request, _: Planner) -> Response:
    """The latest annotated frame (JPEG)."""
    jpeg = getattr(_pipeline(request), "latest_jpeg", None)
    if jpeg is None:
        raise HTTPException(503, "no camera frame yet")
    return Response(jpeg, media_type="image/jpeg", headers={"Cache-Control": "no-store"})


@router.get("/stream.mjpeg", responses=errors(401, 409))
@any_loop
async def stream(
    request: Request,
    token: str | None = Query(None, max_length=256),
    max_fps: float = Query(5.0, gt=0.0, le=30.0, allow_inf_nan=False),
) -> StreamingResponse:
    """MJPEG stream of the annotated frames; ``?token=`` for an <img> tag."""
    authenticate_request(request, token)
    pipeline = _pipeline(request)

    async def parts() -> AsyncIterator[bytes]:
        last: bytes | None = None
        while True:
            jpeg = getattr(pipeline, "latest_jpeg", None)
            if jpeg is not None and jpeg is not last:
                last = jpeg
                yield (
                    (
                        f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                        f"Content-Length: {len(jpeg)}\r\n\r\n"
                    ).encode()
                    + jpeg
                    + b"\r\n"
                )
            await asyncio.sleep(1.0 / max_fps)

    return StreamingResponse(parts(), media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}")
