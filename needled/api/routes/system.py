"""Health, status and metrics: read-only views of the daemon."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse

from needled import __version__
from needled.api.auth import Service
from needled.api.schemas import FaultInfo, Health, Status

router = APIRouter()


@router.get("/api/v1/health", response_model=Health, tags=["system"])
async def health(request: Request) -> Health:
    """200 while the process serves requests (also in FAULT: the process is alive)."""
    return Health(status="ok", state=request.app.state.daemon.state)


@router.get("/api/v1/status", response_model=Status, tags=["system"])
async def status(request: Request) -> Status:
    daemon = request.app.state.daemon
    faults = [FaultInfo(**asdict(f)) for f in daemon.faults]
    return Status(
        name=daemon.cfg.daemon.name,
        version=__version__,
        state=daemon.state,
        lifecycle=daemon.lifecycle,
        position_known=daemon.procedure.position_known,
        mode="simulation" if daemon.cfg.sim.enabled else "hardware",
        uptime_s=round(daemon.uptime_s, 3),
        loop_lag=daemon.lag_probe.snapshot(),
        fault_reason=daemon.procedure.latched_reason if daemon.state == "FAULT" else None,
        latched_reason=daemon.procedure.latched_reason,
        recovery=daemon.procedure.recovery["note"] if daemon.procedure.recovery else None,
        faults=faults,
        components=daemon.component_health(),
    )


@router.get("/metrics", response_class=PlainTextResponse, tags=["system"])
async def metrics(request: Request) -> PlainTextResponse:
    """Prometheus text exposition format."""
    return PlainTextResponse(
        request.app.state.daemon.metrics.render(), media_type="text/plain; version=0.0.4"
    )


@router.get("/api/v1/config", tags=["system"])
async def get_config(request: Request, _: Service) -> Any:
    """The configuration in force (service role). Token hashes are not shown."""
    daemon = request.app.state.daemon
    data = daemon.cfg.model_dump(mode="json")
    data["auth"] = {"tokens": [{"role": t["role"]} for t in data["auth"]["tokens"]]}
    return {"path": str(daemon.config_path) if daemon.config_path else None, "config": data}
