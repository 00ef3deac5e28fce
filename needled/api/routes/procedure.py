"""Procedure state, STOP and reset."""

from __future__ import annotations

import json
from typing import Any

from fastapi import APIRouter, Request

from needled.api.auth import Clinician, Planner, Principal
from needled.api.schemas import ApiModel
from needled.procedure.machine import allowed_triggers, table_json, transition

router = APIRouter(prefix="/api/v1", tags=["procedure"])


class ProcedureView(ApiModel):
    role: str
    state: str
    position_known: bool
    latched_reason: str | None
    # What the caller's role may do now: the panel enables exactly these buttons.
    allowed_actions: list[str]


class StopRequest(ApiModel):
    reason: str = "STOP pressed"


def _view(request: Request, principal: Principal) -> ProcedureView:
    m = request.app.state.daemon.procedure
    actions = [t for t in allowed_triggers(m.state) if principal.role in transition(t).roles]
    if m.state.value in ("FAULT", "ESTOP") and principal.at_least("clinician"):
        actions.append("reset")
    return ProcedureView(
        role=principal.role,
        state=m.state.value,
        position_known=m.position_known,
        latched_reason=m.latched_reason,
        allowed_actions=actions,
    )


@router.get("/procedure", response_model=ProcedureView)
async def get_procedure(
    request: Request,
    principal: Planner,
) -> ProcedureView:
    return _view(request, principal)


@router.get("/procedure/table")
async def get_table(_: Planner) -> Any:
    """The transition table the daemon enforces (states, triggers, roles)."""
    return json.loads(table_json())


@router.post(
    "/stop",
    response_model=ProcedureView,
    openapi_extra={
        "requestBody": {
            "required": False,
            "content": {"application/json": {"schema": StopRequest.model_json_schema()}},
        }
    },
)
async def stop(request: Request, principal: Planner) -> ProcedureView:
    """STOP: halts all motion (the motors hold) and latches ESTOP. Any valid token.

    The body is optional and read leniently: a malformed or unexpected body must never
    keep the robot from stopping (it is noted in the reason instead)."""
    reason = "STOP pressed"
    raw = await request.body()
    if raw:
        try:
            data = json.loads(raw)
            if isinstance(data, dict) and isinstance(data.get("reason"), str):
                reason = data["reason"]
            else:
                reason = "STOP (request body without a text reason)"
        except ValueError:
            reason = "STOP (request body not JSON)"
    daemon = request.app.state.daemon
    await daemon.emergency_stop(
        f"{reason[:200]} ({principal.role} {principal.token_id})", actor=principal.role
    )
    return _view(request, principal)


@router.post("/reset", response_model=ProcedureView)
async def reset(
    request: Request,
    principal: Clinician,
) -> ProcedureView:
    """Leave FAULT/ESTOP: READY if the position is still known, else UNCALIBRATED."""
    await request.app.state.daemon.service.reset(principal.role)
    return _view(request, principal)
