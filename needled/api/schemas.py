"""Response and request models of the REST API (units and frames in field names)."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import HTTPException
from pydantic import BaseModel, ConfigDict

from needled.settings_base import NumbersNotBools


class ApiModel(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RequestModel(ApiModel, NumbersNotBools):
    """A request body. JSON's true and false are no numbers, as the schema says, but pydantic
    reads them as 1 and 0: ``"entry_mm": [0, 0, false]`` planned a line. A field whose type
    has no bool in it refuses one anywhere in its value."""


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
    """Every refusal but a 422 (whose ``detail`` is FastAPI's list of field errors)."""

    detail: str
    # 409: the procedure's state when the request was refused.
    state: str | None = None
    # 500: the id under which the failure was logged.
    error_id: str | None = None


ERROR_DESCRIPTIONS = {
    401: "no bearer token, or one that is not configured",
    403: "the token's role may not do this (the role needed is named)",
    409: "refused in the procedure's current state (named in `state`); nothing changed",
    503: "what the request needs is not there (the simulator, a camera frame, a component)",
}


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for a route's refusals, all in :class:`ErrorBody`'s shape."""
    return {c: {"model": ErrorBody, "description": ERROR_DESCRIPTIONS[c]} for c in codes}


def unprocessable(message: str, loc: tuple[str, ...] = ("body",)) -> HTTPException:
    """A 422 for a request whose fields are valid alone but not together (degenerate
    fiducials, a fault the simulator refuses), in the shape FastAPI gives field errors and
    the OpenAPI declares for 422: ``{"detail": [{"loc", "msg", "type"}]}``, so a client
    reads every 422 one way."""
    return HTTPException(422, [{"loc": list(loc), "msg": message, "type": "value_error"}])


# ---------------------------------------------------------------- procedure responses
Matrix4 = list[list[float]]


class RegistrationInfo(ApiModel):
    """A loaded registration: where it came from, and ``T_robot_scanner_ras`` (mm)."""

    source: str
    frame: str
    time_unix_s: float
    T_robot_scanner_ras: Matrix4


class PlanView(ApiModel):
    """A plan as the planner found it. ``target_mm``/``entry_mm`` are the request as sent
    (in ``frame``), ``registration`` what took them to the robot's frame (None for robot
    requests), ``zero_offsets_steps`` the step model's zero counts (channel -> count at
    joint zero) the ``steps`` count from: enough for a client to check the plan alone."""

    plan_id: str
    created_unix_s: float
    frame: str
    target_mm: list[float]
    entry_mm: list[float] | None
    registration: RegistrationInfo | None
    zero_offsets_steps: dict[str, float]
    target_robot_mm: list[float]
    entry_robot_mm: list[float] | None
    reachable: bool
    reason: str | None
    electrode: str | None = None  # "<set>/<n>" when the plan positions one of a set
    # Reachable plans only:
    steps: dict[str, int] | None = None
    joints: dict[str, float] | None = None
    insertion_depth_mm: float | None = None
    predicted_tip_error_mm: float | None = None
    entry_deviation_mm: float | None = None


class CurrentPlan(ApiModel):
    plan: PlanView | None


class PlanAction(ApiModel):
    """The procedure's state after an approve or a cancel."""

    state: str
    plan_id: str | None = None


class RegistrationResult(ApiModel):
    frame: str
    fiducials: int
    fre_mm: float
    expected_fre_mm: float
    residuals_mm: list[float]
    predicted_tre_at_robot_origin_mm: float
    T_robot_scanner: Matrix4


class RegistrationView(ApiModel):
    loaded: bool
    source: str | None = None
    frame: str | None = None
    time_unix_s: float | None = None
    T_robot_scanner_ras: Matrix4 | None = None


class MotorTruth(ApiModel):
    channel: int
    motor: int
    joint: str
    rack_steps: int
    lost_steps: int


class SimLateness(ApiModel):
    """How late this PC ran the simulated devices since they started: the MCU clock's longest
    gap between ticks and how many passed 50 ms, and the longest wall time between two
    camera frames. What a freshness fault is told apart by: the simulator held back, or the
    daemon fell behind (a real MCU and camera are their own hardware)."""

    mcu_clock_gap_max_ms: float
    mcu_clock_stalls: int
    # The longest stall, in parts (ms): wall_ms, ran_ms, runnable_ms (waited for a CPU),
    # blocked_ms (an fsync, the GIL, sleeping). None: no tick was ever late past 50 ms.
    mcu_clock_worst_stall: dict[str, float] | None
    camera_frame_gap_max_ms: float


class TruthView(ApiModel):
    """Simulation only: the true joints (unit in each key), motors and needle tip."""

    joints: dict[str, float]
    motors: list[MotorTruth]
    needle_tip_mm: list[float] | None
    lateness: SimLateness
