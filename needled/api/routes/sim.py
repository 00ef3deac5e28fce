"""Simulation only: the simulator's ground truth and fault injection.

Mounted only when ``[sim] enabled``: with real hardware these routes do not exist.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Request
from pydantic import ConfigDict, Field, StrictBool

from needled.api.auth import Planner, Service
from needled.api.loops import ControlRoute
from needled.api.schemas import (
    RequestModel,
    SimLateness,
    TruthView,
    errors,
    unprocessable,
)
from needled.motion.protocol_table import CHANNELS

router = APIRouter(prefix="/api/v1/sim", tags=["simulation"], route_class=ControlRoute)


# A bool is refused by RequestModel; 1.0 still is an integer, as JSON Schema has it.
Probability = Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]


def _kinds() -> dict[str, Any]:
    """What each kind needs, in the schema (``oneOf``) as the simulator checks it: a client
    generating requests from the OpenAPI never builds one the simulator refuses."""
    return {
        "oneOf": [
            {"properties": {"kind": {"const": "mcu_reset"}}},
            {
                "required": ["pressed"],
                "properties": {"kind": {"const": "estop_pin"}, "pressed": {"type": "boolean"}},
            },
            {
                "required": ["channel", "stalled"],
                "properties": {
                    "kind": {"const": "motor_stall"},
                    "channel": {"type": "integer"},
                    "stalled": {"type": "boolean"},
                },
            },
            {
                "properties": {"kind": {"const": "link_bytes"}},
                "anyOf": [
                    {
                        "required": ["drop_probability"],
                        "properties": {"drop_probability": {"type": "number"}},
                    },
                    {
                        "required": ["corrupt_probability"],
                        "properties": {"corrupt_probability": {"type": "number"}},
                    },
                ],
            },
        ]
    }


class FaultRequest(RequestModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra=_kinds())

    kind: Literal["mcu_reset", "estop_pin", "link_bytes", "motor_stall"] = Field(
        description="mcu_reset: the MCU reboots (position lost); estop_pin: the e-stop "
        "input; link_bytes: byte faults on the serial line in both directions; "
        "motor_stall: a channel's motors stop following their valves (air line off)"
    )
    pressed: StrictBool | None = Field(default=None, description="estop_pin: pressed or released")
    channel: Annotated[int, Field(ge=0, le=CHANNELS - 1)] | None = Field(
        default=None, description="motor_stall: the channel (the MCU's)"
    )
    stalled: StrictBool | None = Field(default=None, description="motor_stall: on or off")
    drop_probability: Probability | None = None
    corrupt_probability: Probability | None = None


def _sim(request: Request) -> Any:
    sim = request.app.state.ctx.sim
    if sim is None:
        raise HTTPException(409, "the simulated robot is not running")
    return sim


async def _ask(request: Request, op: str, **args: Any) -> dict[str, Any]:
    try:
        reply: dict[str, Any] = await _sim(request).request(op, **args)
    except Exception as exc:  # the simulator refused (bad arguments) or is gone
        if "not reachable" in str(exc) or "closed" in str(exc):
            raise HTTPException(503, str(exc)) from None
        raise unprocessable(str(exc)) from None
    return reply


@router.get("/truth", response_model=TruthView, responses=errors(401, 409, 503))
async def truth(request: Request, _: Planner) -> Any:
    """True joint values, motor positions and lost steps; the true needle tip once inserted
    (from the simulator's control channel)."""
    t = await _ask(request, "truth")
    units = t["units"]
    return {
        "joints": {
            (f"{j}_rad" if units[j] == "rad" else f"{j}_mm"): (v if units[j] == "rad" else v * 1e3)
            for j, v in t["joints_si"].items()
        },
        "motors": t["motors"],
        "needle_tip_mm": t["needle_tip_mm"],
        "lateness": {k: t[k] for k in SimLateness.model_fields},
    }


@router.post("/faults", responses=errors(401, 403, 409, 503))
async def inject(request: Request, body: FaultRequest, _: Service) -> Any:
    """Inject a fault (service role: it can fault a running procedure)."""
    args = body.model_dump(exclude_none=True)
    kind = args.pop("kind")
    reply = await _ask(request, "fault", kind=kind, **args)
    await request.app.state.ctx.journal.append("sim.fault", body.model_dump())
    return reply
