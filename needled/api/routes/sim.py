"""Simulation only: the simulator's ground truth and fault injection.

Mounted only when ``[sim] enabled``: with real hardware these routes do not exist.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Request
from pydantic import Field

from needled.api.auth import Planner, Service
from needled.api.schemas import ApiModel

router = APIRouter(prefix="/api/v1/sim", tags=["simulation"])

Probability = Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]


class FaultRequest(ApiModel):
    kind: Literal["mcu_reset", "estop_pin", "link_bytes", "motor_stall"] = Field(
        description="mcu_reset: the MCU reboots (position lost); estop_pin: the e-stop "
        "input; link_bytes: byte faults on the serial line in both directions; "
        "motor_stall: a channel's motors stop following their valves (air line off)"
    )
    pressed: bool | None = Field(default=None, description="estop_pin: pressed or released")
    channel: int | None = Field(default=None, ge=0, description="motor_stall: the channel")
    stalled: bool | None = Field(default=None, description="motor_stall: on or off")
    drop_probability: Probability | None = None
    corrupt_probability: Probability | None = None


def _stack(request: Request) -> Any:
    stack = request.app.state.daemon.motion.stack
    if stack is None or stack.sim_mcu is None or stack.truth is None:
        raise HTTPException(409, "the simulated robot is not running")
    return stack


@router.get("/truth")
async def truth(request: Request, _: Planner) -> Any:
    """True joint values, motor positions and lost steps; the true needle tip once inserted."""
    stack = _stack(request)
    joints = stack.truth.joint_positions()
    service = request.app.state.daemon.service
    return {
        "joints": {
            (f"{j}_rad" if j == "Joint_0" else f"{j}_mm"): (v if j == "Joint_0" else v * 1e3)
            for j, v in joints.items()
        },
        "motors": [
            {
                "channel": t.channel,
                "motor": t.motor,
                "joint": t.joint,
                "rack_steps": t.steps,
                "lost_steps": t.lost_steps,
            }
            for t in stack.truth.truth()
        ],
        "needle_tip_mm": list(tip) if (tip := service.insert.true_tip_mm) else None,
    }


@router.post("/faults")
async def inject(request: Request, body: FaultRequest, _: Service) -> Any:
    """Inject a fault (service role: it can fault a running procedure)."""
    stack = _stack(request)
    mcu = stack.sim_mcu
    if body.kind == "mcu_reset":
        mcu.reset()
    elif body.kind == "estop_pin":
        if body.pressed is None:
            raise HTTPException(422, "estop_pin needs pressed: true or false")
        mcu.set_estop(body.pressed)
    elif body.kind == "motor_stall":
        if body.channel is None or body.stalled is None:
            raise HTTPException(422, "motor_stall needs channel and stalled")
        if body.channel >= stack.truth.channels:
            raise HTTPException(
                422, f"channel {body.channel}: the robot has {stack.truth.channels}"
            )
        (stack.truth.stalled.add if body.stalled else stack.truth.stalled.discard)(body.channel)
    else:
        if body.drop_probability is None and body.corrupt_probability is None:
            raise HTTPException(422, "link_bytes needs drop_probability or corrupt_probability")
        for faults in (mcu.rx_faults, mcu.tx_faults):
            if body.drop_probability is not None:
                faults.drop_probability = body.drop_probability
            if body.corrupt_probability is not None:
                faults.corrupt_probability = body.corrupt_probability
    await request.app.state.daemon.journal.append("sim.fault", body.model_dump())
    return {"injected": body.kind}
