"""Multi-electrode IRE plans: a set laid out by a pattern or given electrode by electrode,
each electrode checked; positioned one after another (``next`` → approve → insert →
release); the electrodes in the patient, which every later plan and move keeps clear of."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Request
from pydantic import ConfigDict, Field, model_validator

from needled.api.auth import Clinician, Planner
from needled.api.loops import ControlRoute
from needled.api.routes.clinical import Point_mm
from needled.api.schemas import ApiModel, PlanView, RequestModel, errors
from needled.procedure.electrodes import MAX_SPACING_MM, MIN_SPACING_MM, PATTERN_SIZES

router = APIRouter(prefix="/api/v1", tags=["electrodes"], route_class=ControlRoute)

SetId = Annotated[str, Path(pattern=r"^[0-9a-f]{8}$")]
Pattern = Literal["pair", "triangle", "square", "pentagon", "hexagon", "row"]


_ABSENT: dict[str, Any] = {"type": "null"}  # left out, or null: the same to the model


def _layouts() -> dict[str, Any]:
    """The three layouts the validator accepts, in the schema too (``oneOf``): a client
    that generates requests from the OpenAPI (a planning system, schemathesis) then never
    builds a schema-valid request the daemon refuses."""
    placed = {"centre_mm": {"type": "array"}, "spacing_mm": {"type": "number"}}
    return {
        "oneOf": [
            {
                "required": ["pattern", "centre_mm", "spacing_mm"],
                "properties": {
                    "pattern": {"enum": list(PATTERN_SIZES)},
                    "count": _ABSENT,
                    "targets_mm": _ABSENT,
                    **placed,
                },
            },
            {
                "required": ["pattern", "count", "centre_mm", "spacing_mm"],
                "properties": {
                    "pattern": {"const": "row"},
                    "count": {"type": "integer"},
                    "targets_mm": _ABSENT,
                    **placed,
                },
            },
            {
                "required": ["targets_mm"],
                "properties": {
                    "targets_mm": {"type": "array"},
                    "pattern": _ABSENT,
                    "count": _ABSENT,
                },
            },
        ]
    }


class ElectrodeSetRequest(RequestModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra=_layouts())

    frame: Literal["robot", "scanner_lps", "scanner_ras"]
    pattern: Pattern | None = Field(
        default=None,
        description=f"a regular polygon ({', '.join(PATTERN_SIZES)}) or a row of `count`",
    )
    count: int | None = Field(default=None, ge=2, le=6, description="a row's electrodes")
    centre_mm: Point_mm | None = Field(default=None, description="the pattern's centre")
    spacing_mm: float | None = Field(
        default=None,
        ge=MIN_SPACING_MM,
        le=MAX_SPACING_MM,
        allow_inf_nan=False,
        description="the pattern's side: neighbouring electrodes this far apart (mm)",
    )
    targets_mm: list[Point_mm] | None = Field(
        default=None, min_length=2, max_length=6, description="or the tips given one by one"
    )
    entry_mm: Point_mm | None = Field(
        default=None, description="optional: the set's axis from here to its centre"
    )
    convergence_deg: float = Field(default=0.0, ge=0.0, le=20.0, allow_inf_nan=False)
    orientation_deg: float = Field(default=0.0, ge=-180.0, le=180.0, allow_inf_nan=False)
    active_tip_mm: float = Field(default=20.0, gt=0.0, le=60.0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _one_layout(self) -> ElectrodeSetRequest:
        by_pattern = self.pattern is not None
        if by_pattern == (self.targets_mm is not None):
            raise ValueError("give either a pattern (with centre_mm and spacing_mm) or targets_mm")
        if by_pattern and (self.centre_mm is None or self.spacing_mm is None):
            raise ValueError("a pattern needs centre_mm and spacing_mm")
        if (self.pattern == "row") != (self.count is not None):
            raise ValueError("count goes with a row, and a row needs it")
        return self


class ElectrodeCheck(ApiModel):
    name: str
    target_robot_mm: list[float]
    entry_robot_mm: list[float]
    reachable: bool
    reason: str | None
    insertion_depth_mm: float | None = None
    tilt_from_vertical_deg: float | None = None
    predicted_tip_error_mm: float | None = None


class ElectrodeSetResult(ApiModel):
    set_id: str | None = Field(description="kept for `next` when feasible")
    feasible: bool
    reasons: list[str]
    pattern: str | None
    nearest_spacing_mm: list[float]
    electrodes: list[ElectrodeCheck]


class RemovedResult(ApiModel):
    removed: int


def _service(request: Request) -> Any:
    return request.app.state.ctx.service


@router.post("/electrode-sets", response_model=ElectrodeSetResult, responses=errors(401, 409))
async def create_set(request: Request, body: ElectrodeSetRequest, principal: Planner) -> Any:
    """Lay out a set and check every electrode: reachable, and clear of the electrodes in
    the patient and of the set's earlier ones as they will stand. Changes no state."""
    return await _service(request).electrode_sets.create(
        body.frame,
        principal.role,
        centre_mm=body.centre_mm,
        pattern=body.pattern,
        count=body.count,
        spacing_mm=body.spacing_mm,
        targets_mm=body.targets_mm,
        entry_mm=body.entry_mm,
        convergence_deg=body.convergence_deg,
        orientation_deg=body.orientation_deg,
        active_tip_mm=body.active_tip_mm,
    )


@router.post("/electrode-sets/{set_id}/next", response_model=PlanView, responses=errors(401, 409))
async def next_electrode(request: Request, set_id: SetId, principal: Planner) -> Any:
    """Plan the set's next electrode (PLANNED when reachable and clear, for approval)."""
    plan = await _service(request).electrode_sets.next(set_id, principal.role)
    return plan.as_dict()


@router.get("/electrodes", responses=errors(401))
async def electrodes(request: Request, _: Planner) -> Any:
    """The electrodes in the patient (obstacles) and the sets."""
    svc = _service(request)
    return {
        "in_patient": svc.in_patient.as_list(),
        "clearance_mm": svc.cfg.electrode_clearance_mm,
        "sets": svc.electrode_sets.as_list(),
    }


@router.post("/electrodes/removed", response_model=RemovedResult, responses=errors(401, 403, 409))
async def electrodes_removed(request: Request, principal: Clinician) -> Any:
    """The clinician confirms every electrode is out of the patient (journaled)."""
    return {"removed": await _service(request).electrodes_removed(principal.role)}
