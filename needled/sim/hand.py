"""The daemon's side of the simulated hand: the clinician's part in an insertion, played by
the simulator (load, push, complete, withdraw, let go), and the truth it answers with.

Only plan values go to the simulator and only its truth comes back, for the journal's
``sim_*`` fields and the benches; nothing here feeds guidance or control.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from needled.procedure.insert import TrueNeedle
from needled.sim.control import SimClient, SimError

log = logging.getLogger(__name__)


class SimHand:
    """:class:`needled.procedure.insert.SimulatedHand` over the simulator's control channel."""

    def __init__(self, client: Callable[[], SimClient | None]) -> None:
        self._client = client

    async def _ask(self, op: str, **args: Any) -> dict[str, Any] | None:
        client = self._client()
        if client is None:
            return None
        try:
            return await client.request(op, **args)
        except SimError as exc:  # the truth is a simulator's extra: never fail the clinician
            log.warning("simulated hand not answered", extra={"op": op, "reason": str(exc)})
            return None

    async def load(self, planned: dict[str, float], push_m: float, roll_rad: float = 0.0) -> None:
        await self._ask(
            "load_needle", push_from_top_guide_m=push_m, planned_joints=planned, roll_rad=roll_rad
        )

    async def complete(self, planned: dict[str, float], push_m: float) -> TrueNeedle | None:
        reply = await self._ask(
            "insert_needle", push_from_top_guide_m=push_m, planned_joints=planned
        )
        if reply is None:
            return None
        x, y, z = reply["tip_mm"]
        return TrueNeedle((float(x), float(y), float(z)), float(reply["depth_mm"]))

    async def push(self, push_m: float) -> None:
        await self._ask("push_needle", push_from_top_guide_m=push_m)

    async def withdraw(self) -> None:
        await self._ask("withdraw_needle")

    async def remove(self) -> None:
        await self._ask("retract_needle")
