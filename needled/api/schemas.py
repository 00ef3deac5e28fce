"""Response and request models of the REST API (units and frames in field names)."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import HTTPException
from pydantic import BaseModel, ConfigDict


class ApiModel(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Health(ApiModel):
    status: Literal["ok"]
    state: str


class Readiness(ApiModel):
    ready: bool
    # What is still missing, by part ("mcu", "camera", "daemon"): empty when ready.
    missing: dict[str, str]


class LoopLag(ApiModel):
    last_ms: float
    p50_ms: float
    p99_ms: float
    max_ms: float


class FaultInfo(ApiModel):
    source: str
    reason: str
    time_unix_s: float


class ComponentHealth(ApiModel):
    model_config = ConfigDict(extra="allow")
    ok: bool
    detail: str | None = None


class Status(ApiModel):
    name: str
    version: str
    state: str
    lifecycle: str
    position_known: bool
    mode: Literal["simulation", "hardware"]
    uptime_s: float
    loop_lag: LoopLag
    fault_reason: str | None
    # FAULT or ESTOP: the cause of the latch (source and reason); None otherwise.
    latched_reason: str | None = None
    # After a restart that found the procedure under way: what it means now.
    recovery: str | None = None
    faults: list[FaultInfo]
    components: dict[str, ComponentHealth]
    # The robot model in use: the identification loaded at start (None: the URDF and
    # motor config as given) and the camera's calibration file ("" = its own values).
    identification: dict[str, Any] | None = None
    camera_calibration: str = ""


class ErrorBody(ApiModel):
    detail: Any


def unprocessable(message: str, loc: tuple[str, ...] = ("body",)) -> HTTPException:
    """A 422 for a request whose fields are valid alone but not together (degenerate
    fiducials, a fault the simulator refuses), in the shape FastAPI gives field errors and
    the OpenAPI declares for 422: ``{"detail": [{"loc", "msg", "type"}]}``, so a client
    reads every 422 one way."""
    return HTTPException(422, [{"loc": list(loc), "msg": message, "type": "value_error"}])
