"""Health, status and metrics: read-only views of the daemon."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, PlainTextResponse

from needled import __version__
from needled.api.auth import Service
from needled.api.loops import ControlRoute
from needled.api.schemas import FaultInfo, Health, Readiness, Status, errors

router = APIRouter(route_class=ControlRoute)


@router.get("/api/v1/health", response_model=Health, tags=["system"])
async def health(request: Request) -> Health:
    """200 while the process serves requests (also in FAULT: the process is alive)."""
    return Health(status="ok", state=request.app.state.ctx.service.machine.state)


@router.get(
    "/api/v1/ready",
    response_model=Readiness,
    responses={503: {"model": Readiness, "description": "alive but not ready: what is missing"}},
    tags=["system"],
)
async def ready(request: Request) -> JSONResponse:
    """200 once the daemon can do what it is asked (the MCU identified, the camera
    streaming), 503 with what is missing before that; /health says only that it is alive.
    systemd's READY waits for the same."""
    missing = request.app.state.ctx.system.readiness()
    body = Readiness(ready=not missing, missing=missing)
    return JSONResponse(body.model_dump(), status_code=503 if missing else 200)


@router.get("/api/v1/status", response_model=Status, tags=["system"])
async def status(request: Request) -> Status:
    ctx = request.app.state.ctx
    system, m = ctx.system, ctx.service.machine
    faults = [FaultInfo(**asdict(f)) for f in system.faults]
    return Status(
        name=ctx.name,
        version=__version__,
        state=m.state,
        lifecycle=system.lifecycle,
        position_known=m.position_known,
        mode=ctx.mode,
        uptime_s=round(system.uptime_s, 3),
        loop_lag=system.loop_lag(),
        fault_reason=m.latched_reason if m.state == "FAULT" else None,
        latched_reason=m.latched_reason,
        recovery=m.recovery["note"] if m.recovery else None,
        faults=faults,
        components=system.component_health(),
        **ctx.service.model_in_use(),
    )


@router.get("/metrics", response_class=PlainTextResponse, tags=["system"])
async def metrics(request: Request) -> PlainTextResponse:
    """Prometheus text exposition format."""
    return PlainTextResponse(
        request.app.state.ctx.system.metrics_text(), media_type="text/plain; version=0.0.4"
    )


@router.get("/api/v1/config", tags=["system"], responses=errors(401, 403))
async def get_config(request: Request, _: Service) -> Any:
    """The configuration in force (service role). Token hashes are not shown."""
    return request.app.state.ctx.system.config_view()
