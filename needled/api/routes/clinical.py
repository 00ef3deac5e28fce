"""Calibration, targets and plans, approval, insertion: the procedure's requests.

Every request is validated by its model (422 with field errors), checked against the
procedure's state (409 naming the state) and role (403), and changes nothing when refused.
"""

from __future__ import annotations

import time
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Path, Request, Response
from pydantic import Field

from needled.api.auth import Clinician, Planner
from needled.api.loops import ControlRoute
from needled.api.schemas import (
    ApiModel,
    CurrentPlan,
    PlanAction,
    PlanView,
    RegistrationResult,
    RegistrationView,
    RequestModel,
    errors,
    unprocessable,
)
from needled.kinematics.registration import expected_fre, register_rigid

router = APIRouter(prefix="/api/v1", tags=["procedure"], route_class=ControlRoute)

# Finite, and within a metre of the robot: anything else is a unit or frame mistake.
Coordinate_mm = Annotated[float, Field(ge=-1000.0, le=1000.0, allow_inf_nan=False)]
Point_mm = tuple[Coordinate_mm, Coordinate_mm, Coordinate_mm]
PlanId = Annotated[str, Path(pattern=r"^[0-9a-f]{12}$")]


class TargetRequest(RequestModel):
    frame: Literal["robot", "scanner_lps", "scanner_ras"] = Field(
        description="frame of the coordinates; scanner frames need a registration"
    )
    target_mm: Point_mm = Field(description="target [x, y, z] in mm; below the skin (z < 0)")
    entry_mm: Point_mm | None = Field(
        default=None, description="optional entry point [x, y, z] in mm: fixes the line"
    )
    rule: Literal["least_tilt", "least_motion"] | None = Field(
        default=None, description="target-only requests: how to pick the line"
    )


class FiducialPair(RequestModel):
    robot_mm: Point_mm
    scanner_mm: Point_mm


class RegistrationRequest(RequestModel):
    frame: Literal["scanner_lps", "scanner_ras"]
    fiducials: list[FiducialPair] = Field(min_length=3, max_length=100)
    # Expected fiducial localisation error (mm RMS), for the predicted TRE.
    fle_mm: float = Field(default=0.5, gt=0.0, le=20.0, allow_inf_nan=False)


class CalibrationView(ApiModel):
    state: str
    running: bool
    result: dict[str, Any] | None
    error: str | None


class InsertionView(ApiModel):
    state: str
    guidance: dict[str, Any]
    # Once the clinician confirmed the insertion complete (needle.final, as journaled, and
    # when): until the needle leaves the guides. sim_true_* only in simulation.
    result: dict[str, Any] | None = None


def _service(request: Request) -> Any:
    return request.app.state.ctx.service


@router.post(
    "/calibration", status_code=202, response_model=CalibrationView, responses=errors(401, 403, 409)
)
async def start_calibration(request: Request, principal: Clinician) -> CalibrationView:
    """Start vision-guided zeroing (the robot moves). Poll GET or watch the events."""
    await _service(request).start_calibration(principal.role)
    return await get_calibration(request, principal)


@router.get("/calibration", response_model=CalibrationView, responses=errors(401))
async def get_calibration(request: Request, _: Planner) -> CalibrationView:
    svc = _service(request)
    return CalibrationView(
        state=svc.machine.state.value,
        running=svc.machine.state.value == "CALIBRATING",
        result=svc.calibration.as_dict() if svc.calibration else None,
        error=svc.calibration_error,
    )


@router.post("/targets", response_model=PlanView, responses=errors(401, 409))
async def submit_target(
    request: Request, response: Response, body: TargetRequest, principal: Planner
) -> Any:
    """Plan a needle line to a target. Reachable → PLANNED, awaiting the clinician's
    approval; unreachable → the reason, and nothing changes. The ``Server-Timing`` header
    says how long the daemon took (``plan;dur=`` ms: planning, the clearance check and the
    journal's commits), apart from the network and the client's own scheduling."""
    t0 = time.perf_counter()
    plan = await _service(request).submit_target(
        body.frame, body.target_mm, body.entry_mm, body.rule, principal.role
    )
    response.headers["Server-Timing"] = f"plan;dur={(time.perf_counter() - t0) * 1000.0:.2f}"
    return plan.as_dict()


@router.get("/plans/current", response_model=CurrentPlan, responses=errors(401))
async def current_plan(request: Request, _: Planner) -> Any:
    plan = _service(request).plan
    return {"plan": plan.as_dict() if plan else None}


class PlanPicture(ApiModel):
    """A plan drawn for the clinician (robot frame, mm)."""

    plan_id: str
    top_guide_mm: list[float]
    bottom_guide_mm: list[float]
    skin_mm: list[float] = Field(description="where the needle line crosses the skin (z = 0)")
    tip_mm: list[float] = Field(description="the tip pushed the planned depth along the line")
    target_mm: list[float]
    tilt_from_vertical_deg: float
    depth_mm: float = Field(description="insertion depth below the skin along the needle")
    move_travel_s: float | None = Field(description="the motors' least time; None if unknown")
    move_time_estimate_s: float | None = Field(description="with the camera's checks")
    workspace_at_depth_mm: list[tuple[float, float]] = Field(
        description="outline (x, y) of the reachable tips at this depth"
    )
    electrodes_in_patient: list[dict[str, Any]] = Field(
        default_factory=list, description="each: name, tip_mm, up_mm (a point up its line)"
    )


@router.get("/plans/{plan_id}/picture", response_model=PlanPicture, responses=errors(401, 409))
async def plan_picture(request: Request, plan_id: PlanId, _: Planner) -> Any:
    """The current plan as the panel draws it: top and side views, tilt, depth, move time."""
    return await _service(request).plan_picture(plan_id)


@router.post(
    "/plans/{plan_id}/approve",
    status_code=202,
    response_model=PlanAction,
    responses=errors(401, 403, 409),
)
async def approve(request: Request, plan_id: PlanId, principal: Clinician) -> Any:
    """The clinician approves exactly this plan: the robot moves to it."""
    await _service(request).approve(plan_id, principal.role)
    return {"state": _service(request).machine.state.value, "plan_id": plan_id}


@router.post("/plans/{plan_id}/cancel", response_model=PlanAction, responses=errors(401, 409))
async def cancel(request: Request, plan_id: PlanId, principal: Planner) -> Any:
    await _service(request).cancel_plan(plan_id, principal.role)
    return {"state": _service(request).machine.state.value}


@router.get("/insertion", response_model=InsertionView, responses=errors(401))
async def insertion(request: Request, _: Planner) -> InsertionView:
    svc = _service(request)
    return InsertionView(
        state=svc.machine.state.value, guidance=svc.guidance(), result=svc.insert.final
    )


@router.post("/insertion/{action}", response_model=InsertionView, responses=errors(401, 403, 409))
async def insertion_action(
    request: Request,
    action: Literal["start", "complete", "retract", "retracted", "release"],
    principal: Clinician,
) -> InsertionView:
    """The clinician confirms each step of the manual insertion."""
    svc = _service(request)
    await svc.insertion(action, principal.role)
    return InsertionView(
        state=svc.machine.state.value, guidance=svc.guidance(), result=svc.insert.final
    )


@router.post("/registration", response_model=RegistrationResult, responses=errors(401))
async def register(request: Request, body: RegistrationRequest, principal: Planner) -> Any:
    """Rigid point registration scanner → robot from fiducial pairs (SVD, reflection-safe).
    Degenerate fiducials (duplicates, collinear) are refused and nothing changes."""
    src = np.array([f.scanner_mm for f in body.fiducials])
    dst = np.array([f.robot_mm for f in body.fiducials])
    try:
        reg = register_rigid(src, dst)
    except ValueError as exc:  # DegenerateFiducials included
        raise unprocessable(f"registration refused: {exc}", ("body", "fiducials")) from None
    svc = _service(request)
    await svc.set_registration(reg.T_dst_src, f"fiducials by {principal.role}", body.frame)
    return {
        "frame": body.frame,
        "fiducials": len(body.fiducials),
        "fre_mm": reg.fre,
        "expected_fre_mm": expected_fre(len(body.fiducials), body.fle_mm),
        "residuals_mm": [float(r) for r in reg.residuals],
        # At the robot's origin (the skin over the rotation axis), where targets cluster.
        "predicted_tre_at_robot_origin_mm": reg.predicted_tre(
            np.linalg.inv(reg.T_dst_src)[:3, 3], body.fle_mm
        ),
        "T_robot_scanner": reg.T_dst_src.tolist(),
    }


@router.get("/registration", response_model=RegistrationView, responses=errors(401))
async def get_registration(request: Request, _: Planner) -> Any:
    svc = _service(request)
    if svc.frames.T_robot_ras is None:
        return {"loaded": False}
    return {
        "loaded": True,
        **(svc.frames.info or {}),
        "T_robot_scanner_ras": svc.frames.T_robot_ras.tolist(),
    }
