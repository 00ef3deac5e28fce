"""Procedure state, STOP and reset."""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
from dataclasses import asdict
from typing import Any

from fastapi import APIRouter, Request
from pydantic import Field

from needled.api.auth import Clinician, Planner, Principal, authenticate_request
from needled.api.loops import ControlRoute, any_loop, control_loop, start_in_control
from needled.api.schemas import ApiModel, RequestModel, errors
from needled.procedure.machine import NEEDLE_IN, allowed_triggers, table_json, transition

router = APIRouter(prefix="/api/v1", tags=["procedure"], route_class=ControlRoute)


class ProgressView(ApiModel):
    """What the moving state is doing (procedure.progress): its stage in words, and the
    move under way, ``move_s`` long from ``move_started_unix_s`` (0: between moves)."""

    activity: str
    stage: str
    move_s: float
    move_started_unix_s: float


class ProcedureView(ApiModel):
    role: str
    state: str
    position_known: bool
    latched_reason: str | None
    # What the caller's role may do now: the panel enables exactly these buttons.
    allowed_actions: list[str]
    # Set after a restart that found the procedure under way (e.g. a needle possibly in
    # the patient): what happened and what it means now.
    recovery: str | None = None
    # The electrodes left in the patient (obstacles to every move), by name.
    electrodes_in_patient: list[str] = Field(default_factory=list)
    # In CALIBRATING, POSITIONING and IDENTIFYING: the stage and the move under way.
    progress: ProgressView | None = None


class StopRequest(RequestModel):
    reason: str = "STOP pressed"


def _view(request: Request, principal: Principal) -> ProcedureView:
    svc = request.app.state.ctx.service
    m = svc.machine
    actions = [t for t in allowed_triggers(m.state) if principal.role in transition(t).roles]
    if m.state.value in ("FAULT", "ESTOP") and principal.at_least("clinician"):
        actions.append("reset")
    inside = [e.name for e in svc.in_patient.electrodes]
    if inside and principal.at_least("clinician") and m.state not in NEEDLE_IN:
        actions.append("electrodes_removed")
    return ProcedureView(
        role=principal.role,
        state=m.state.value,
        position_known=m.position_known,
        latched_reason=m.latched_reason,
        allowed_actions=actions,
        recovery=m.recovery["note"] if m.recovery else None,
        electrodes_in_patient=inside,
        progress=ProgressView(**asdict(p)) if (p := svc.progress.current) is not None else None,
    )


@router.get("/procedure", response_model=ProcedureView, responses=errors(401))
async def get_procedure(
    request: Request,
    principal: Planner,
) -> ProcedureView:
    return _view(request, principal)


@router.get("/procedure/table", responses=errors(401))
async def get_table(_: Planner) -> Any:
    """The transition table the daemon enforces (states, triggers, roles)."""
    return json.loads(table_json())


# STOP reads at most this much of a body, for at most this long, and only after latching.
_STOP_BODY_MAX_BYTES = 4096
_STOP_BODY_TIMEOUT_S = 1.0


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
@any_loop
async def stop(request: Request) -> ProcedureView:
    """STOP: halts all motion (the motors hold) and latches ESTOP. Needs no token.

    It latches before it reads anything it could choke on: no token, a wrong one, any body
    (any size, any content type, malformed) are all a STOP. The body's ``reason`` and the
    token's role, where there are any, only go to the journal with the caller's address."""
    address = f"{request.client.host}:{request.client.port}" if request.client else "unknown"
    # Latched first, on the control loop, before anything of the request is read; its body
    # is read meanwhile here, on the loop whose stream it is (needled/api/loops.py), and
    # handed over: one trip there and back under a crowd, not two.
    reason: concurrent.futures.Future[str] = concurrent.futures.Future()
    answer = start_in_control(_stop, request, address, reason)
    try:
        if control_loop() is None:
            await asyncio.sleep(0)  # one loop: the latch runs now, before the body is read
        reason.set_result(await _stop_reason(request))
    finally:
        if not reason.done():  # this request ended early: the STOP still completes
            reason.set_result("STOP (request body unreadable)")
    return await answer


async def _stop(
    request: Request, address: str, reason: concurrent.futures.Future[str]
) -> ProcedureView:
    svc = request.app.state.ctx.service
    first = f"STOP via REST from {address}"
    shutdown = svc.trip("estop", first, "rest", details={"address": address})
    principal = _principal_or_none(request)
    why = await asyncio.wrap_future(reason)
    # Latched already; now the reason can say what the caller said, and who it was.
    who = f"{principal.role} {principal.token_id}" if principal else "no valid token"
    svc.machine.refine_latched_reason(f"rest: {first}", f"rest: {why} (from {address}, {who})")
    # Journaled while the shutdown runs, not after it: with the journal's group commit the
    # request can share a commit with the shutdown's records (one after the other, a STOP
    # waited for three fsyncs). Answered once both are durable.
    request_record = asyncio.ensure_future(
        svc.journal.append(
            "stop.request",
            {
                "interface": "rest",
                "address": address,
                "role": principal.role if principal else None,
                "token_id": principal.token_id if principal else None,
                "reason": why,
            },
        )
    )
    await asyncio.shield(shutdown)
    await request_record
    return _view(request, principal or Principal("anonymous", ""))


def _principal_or_none(request: Request) -> Principal | None:
    try:
        return authenticate_request(request, None)
    except Exception:  # no token or a wrong one: still a STOP, journaled as anonymous
        return None


async def _stop_reason(request: Request) -> str:
    """The body's text ``reason``, read leniently; never raises."""
    raw = bytearray()
    try:
        async with asyncio.timeout(_STOP_BODY_TIMEOUT_S):
            async for chunk in request.stream():
                raw += chunk
                if len(raw) > _STOP_BODY_MAX_BYTES:
                    return "STOP (request body too large to read)"
        if not raw:
            return "STOP pressed"
        data = json.loads(bytes(raw))
        if isinstance(data, dict) and isinstance(data.get("reason"), str):
            return str(data["reason"])[:200]
        return "STOP (request body without a text reason)"
    except ValueError:  # not UTF-8, not JSON
        return "STOP (request body not JSON)"
    except Exception:  # nested past the parser's depth, cut off, the client gone
        return "STOP (request body unreadable)"


@router.post("/reset", response_model=ProcedureView, responses=errors(401, 403, 409))
async def reset(
    request: Request,
    principal: Clinician,
) -> ProcedureView:
    """Leave FAULT/ESTOP: READY if the position is still known, else UNCALIBRATED."""
    await request.app.state.ctx.service.reset(principal.role)
    return _view(request, principal)
