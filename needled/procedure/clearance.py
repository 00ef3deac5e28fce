"""Whether a move keeps the robot clear of the electrodes in the patient: the configurations
it passes through, as the motors step (every channel at the move rate, each stopping when it
arrives), and the plan's own, checked against them (needled/kinematics/obstacles.py)."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from needled.kinematics.ik import ORDER
from needled.kinematics.obstacles import Clash, Electrode, ObstacleField
from needled.kinematics.service import Kinematics
from needled.kinematics.stepplan import StepPlan
from needled.procedure.insert import NeedleGeometry

# The parts that hold the needle: the two guide carriages and the needle itself.
HOLDERS = frozenset({"top_middle_link_0", "bottom_middle_link_0", "needle_1_0"})


@dataclass(frozen=True)
class Route:
    """A move's way to its plan: ``legs`` first (each the channels moved, alone, to their
    plan's counts), then every channel at once; or refused at its first ``clash``."""

    legs: tuple[dict[int, int], ...] = ()
    clash: Clash | None = None


class Clearance:
    def __init__(self, kinematics: Kinematics, needle: NeedleGeometry, clearance_mm: float) -> None:
        self._kin = kinematics
        self._needle = needle
        self.clearance_mm = clearance_mm
        self._field: ObstacleField | None = None
        # One check at a time: the field's Pinocchio and coal buffers are not shared safely
        # between threads (two plan requests at once would corrupt each other's distances).
        self._busy = asyncio.Lock()

    def _field_for(self, electrodes: tuple[Electrode, ...]) -> ObstacleField:
        model = self._kin.model
        if model is None:
            raise RuntimeError("kinematics not started")
        if (
            self._field is None
            or self._field.electrodes != electrodes
            or self._field.model is not model
        ):
            self._field = ObstacleField(model, electrodes, self.clearance_mm, HOLDERS)
        return self._field

    async def check_move(
        self,
        electrodes: Sequence[Electrode],
        start_steps: dict[int, int] | None,
        plan: StepPlan,
        departing: str | None = None,
    ) -> Clash | None:
        """The first clash of the move from ``start_steps`` to ``plan`` and of the plan's
        configuration (needle inserted), or None: ``route_move``'s clash."""
        return (await self.route_move(electrodes, start_steps, plan, departing)).clash

    async def route_move(
        self,
        electrodes: Sequence[Electrode],
        start_steps: dict[int, int] | None,
        plan: StepPlan,
        departing: str | None = None,
    ) -> Route:
        """How the move from ``start_steps`` reaches ``plan`` clear of the electrodes: all
        channels at once, or, leaving the electrode just let go of, one channel first. A
        move clear of ``departing`` except that a channel with a step or two to go steps a
        holder sideways into it before the others have drawn it off (bench ire, seed 5100:
        2 of 10 rows of 4 refused so, the bottom guide 0.15 mm deeper in it at the first
        step) goes first along the channel that slides the holders off, then the rest."""
        if not electrodes:
            return Route()
        async with self._busy:
            field = self._field_for(tuple(electrodes))
            end_q = field.model.q_from_joints(plan.joints)
            end = dict(plan.steps)
            direct = self._path(start_steps, end) if start_steps else []
            clash = await asyncio.to_thread(field.check_path, [*direct, end_q], departing)
            if clash is None or not start_steps or clash.electrode != departing:
                return Route(clash=clash)
            start = start_steps
            # Longest travel first: the channel that carries the guides off the electrode.
            for c in sorted(end, key=lambda c: -abs(end[c] - start.get(c, end[c]))):
                if end[c] == start.get(c, end[c]):
                    break
                leg = {**{ch: start.get(ch, n) for ch, n in end.items()}, c: end[c]}
                qs = self._path(start, leg) + self._path(leg, end) + [end_q]
                if await asyncio.to_thread(field.check_path, qs, departing) is None:
                    return Route(legs=({c: end[c]},))
            return Route(clash=clash)

    def _path(self, start: dict[int, int], end: dict[int, int]) -> list[np.ndarray]:
        """The configurations a move passes through, a step of the longest channel apart
        (the needle's tip at the skin: it is inserted only once the robot is there)."""
        steps = self._kin.steps
        if steps is None:
            raise RuntimeError("kinematics not started")
        travel = max((abs(end[c] - start.get(c, end[c])) for c in end), default=0)
        out = []
        for k in range(travel + 1):
            counts = {
                c: start.get(c, n)
                + int(np.sign(n - start.get(c, n))) * min(k, abs(n - start.get(c, n)))
                for c, n in end.items()
            }
            q = self.q_at_skin(steps.steps_to_joints(counts))
            if q is not None:
                out.append(q)
        return out

    def q_at_skin(self, actuated: dict[str, float]) -> np.ndarray | None:
        """The configuration of the actuated joints, the needle's tip at the skin."""
        ik, model = self._kin.ik, self._kin.model
        line = self._needle.line_mm(actuated)
        if ik is None or model is None or line is None:
            return None
        top, bottom = (p / 1000.0 for p in line)
        down = (bottom - top) / np.linalg.norm(bottom - top)
        if down[2] >= 0.0:
            return None  # not a line into the patient: no configuration to check
        at_skin = top + down * (-top[2] / down[2])
        psi = ik.geo.s_rot * actuated["Joint_0"]
        q, _depth, _d_top = ik.branch_joints(tuple(at_skin), tuple(down), psi)
        return model.q_from_joints(dict(zip(ORDER, q, strict=True)))
