"""Robot identification (service role): start the sweep, read its progress and result."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Request

from needled.api.auth import Planner, Service
from needled.api.loops import ControlRoute
from needled.api.schemas import errors

router = APIRouter(prefix="/api/v1", tags=["identification"], route_class=ControlRoute)


def _runner(request: Request) -> Any:
    runner = request.app.state.ctx.service.identification
    if runner is None:
        raise HTTPException(503, "identification is not available (no camera configured)")
    return runner


@router.post("/identification", status_code=202, responses=errors(401, 403, 409, 503))
async def start_identification(request: Request, principal: Service) -> Any:
    """Sweep every channel under the camera and fit the robot as built (the robot moves,
    ~3 min; from READY, calibrated). The result is saved as a new version of the
    identification file, which the next start loads."""
    runner = _runner(request)
    await runner.start(principal.role)
    return runner.status()


@router.get("/identification", responses=errors(401, 503))
async def get_identification(request: Request, _: Planner) -> Any:
    """The identification in use (loaded at start), the sweep's progress, the last result
    or why it failed."""
    return _runner(request).status()
