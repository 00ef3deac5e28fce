"""Multi-electrode sets: laid out, every electrode checked (reachable, and clear of the ones
in the patient and of the set's earlier ones as they will stand), then positioned one by one:
each ``next`` makes the next electrode the current plan, for the clinician to approve."""

from __future__ import annotations

import uuid
from typing import TYPE_CHECKING, Any

import numpy as np

from needled.kinematics.obstacles import Electrode
from needled.procedure.electrodes import (
    ENTRY_BACK_MM,
    MAX_SPACING_MM,
    MIN_SPACING_MM,
    PATTERN_SIZES,
    ElectrodeSet,
    layout,
    spacings_mm,
)
from needled.procedure.errors import RequestError
from needled.procedure.frames import Point, as_point, tilt_from_vertical_deg

if TYPE_CHECKING:
    from needled.procedure.plan import Plan
    from needled.procedure.service import ProcedureService


class ElectrodeSets:
    def __init__(self, service: ProcedureService) -> None:
        self._svc = service
        self.sets: dict[str, ElectrodeSet] = {}

    async def create(
        self,
        frame: str,
        actor: str,
        *,
        centre_mm: Point | None = None,
        pattern: str | None = None,
        count: int | None = None,
        spacing_mm: float | None = None,
        targets_mm: list[Point] | None = None,
        entry_mm: Point | None = None,
        convergence_deg: float = 0.0,
        orientation_deg: float = 0.0,
        active_tip_mm: float = 20.0,
    ) -> dict[str, Any]:
        """Lay out and check a set. Feasible: kept (``set_id``), each electrode's plan
        summary; else every electrode's reason, and nothing kept. Journaled either way."""
        svc = self._svc
        to_robot = svc.frames.to_robot_point if frame != "robot" else (lambda p, _f: as_point(p))
        entry = None if entry_mm is None else np.asarray(to_robot(entry_mm, frame))
        if targets_mm is not None:
            tips = [np.asarray(to_robot(t, frame)) for t in targets_mm]
            centre = np.mean(tips, axis=0)
            pattern = "given"
        else:
            if centre_mm is None or pattern is None or spacing_mm is None:
                raise RequestError("a set is a pattern, a centre and a spacing, or targets")
            centre = np.asarray(to_robot(centre_mm, frame))
            tips = []
        size = len(tips) or (count if pattern == "row" else PATTERN_SIZES.get(pattern or ""))
        if size is None or not 2 <= size <= 6:
            raise RequestError("a set has 2 to 6 electrodes (a row: give its count)")
        axis, along = await self._axis(centre, entry)
        if targets_mm is None:
            assert pattern is not None and spacing_mm is not None
            pairs = layout(
                centre,
                axis,
                size,
                spacing_mm,
                convergence_deg,
                orientation_deg,
                row=pattern == "row",
                along=along,
            )
        else:
            pairs = [(t, t - ENTRY_BACK_MM * axis) for t in tips]
        spacing = spacings_mm([t for t, _ in pairs])
        bad_spacing = [
            s for s in spacing if not MIN_SPACING_MM - 1e-6 <= s <= MAX_SPACING_MM + 1e-6
        ]
        set_id = uuid.uuid4().hex[:8]
        rows, obstacles = [], list(svc.in_patient.electrodes)
        for i, (tip, ent) in enumerate(pairs):
            rows.append(await self._check(f"{set_id}/{i + 1}", tip, ent, obstacles))
        reasons = [f"{r['name']}: {r['reason']}" for r in rows if not r["reachable"]]
        if bad_spacing:
            reasons.insert(
                0,
                f"spacing {min(spacing):.1f}-{max(spacing):.1f} mm: electrodes are placed "
                f"{MIN_SPACING_MM:.0f}-{MAX_SPACING_MM:.0f} mm apart",
            )
        result: dict[str, Any] = {
            "set_id": set_id if not reasons else None,
            "feasible": not reasons,
            "reasons": reasons,
            "pattern": pattern,
            "nearest_spacing_mm": [round(s, 3) for s in spacing],
            "electrodes": rows,
        }
        await svc.journal.append(
            "electrode_set.created" if not reasons else "electrode_set.refused",
            {
                **result,
                "frame": frame,
                "actor": actor,
                "convergence_deg": convergence_deg,
                "active_tip_mm": active_tip_mm,
            },
        )
        if not reasons:
            self.sets[set_id] = ElectrodeSet(
                set_id,
                frame,
                [as_point(t) for t, _ in pairs],
                [as_point(e) for _, e in pairs],
                spacing_mm,
                convergence_deg,
                active_tip_mm,
                pattern or "given",
            )
        return result

    async def _axis(
        self, centre: np.ndarray, entry: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The set's axis, entry towards the tips (given, or the planner's for the centre),
        and the way the top guide carriage travels on the centre's plan: the one direction
        in which this frame can follow an electrode it has left in (patterns turn from it)."""
        svc = self._svc
        if entry is not None:
            axis = centre - entry
            if np.linalg.norm(axis) < 1.0:
                raise RequestError("the entry point must lie away from the targets")
            sp = await svc._kin.plan_line(as_point(centre), as_point(entry), None)
        else:
            sp = await svc._kin.plan_target(as_point(centre), None)
        line = svc.needle.line_mm(sp.joints) if sp.reachable else None
        if line is None:
            raise RequestError(f"no needle line reaches the set's centre: {sp.reason}")
        top, bottom = line
        if entry is None:
            axis = bottom - top
        moved = svc.needle.line_mm({**sp.joints, "Joint_3_1": sp.joints["Joint_3_1"] + 1e-3})
        along = (moved[0] - top) if moved is not None else np.array([0.0, 1.0, 0.0])
        return axis / np.linalg.norm(axis), along

    async def _check(
        self, name: str, tip: np.ndarray, entry: np.ndarray, obstacles: list[Electrode]
    ) -> dict[str, Any]:
        """Plan one electrode; when reachable and clear, it joins ``obstacles`` as it will
        stand once inserted (the later electrodes are positioned with it in)."""
        svc = self._svc
        sp = await svc._kin.plan_line(as_point(tip), as_point(entry), None)
        row: dict[str, Any] = {
            "name": name,
            "target_robot_mm": [round(float(x), 3) for x in tip],
            "entry_robot_mm": [round(float(x), 3) for x in entry],
            "reachable": sp.reachable,
            "reason": sp.reason or None,
        }
        if not sp.reachable:
            return row
        clash = await svc.clearance.check_move(obstacles, None, sp)
        if clash is not None:
            row.update(reachable=False, reason=clash.describe())
            return row
        line = svc.needle.line_mm(sp.joints)
        assert line is not None
        planned_tip = svc.needle.tip_mm(sp.joints, sp)
        obstacles.append(Electrode(name, as_point(planned_tip), as_point(line[0])))
        row.update(
            insertion_depth_mm=round(sp.insertion_depth_mm, 3),
            tilt_from_vertical_deg=round(tilt_from_vertical_deg(line[1] - line[0]), 2),
            predicted_tip_error_mm=round(sp.tip_error_mm, 4),
        )
        return row

    async def next(self, set_id: str, actor: str) -> Plan:
        """The set's next electrode as the current plan (checked against the electrodes in
        the patient from where the robot is now)."""
        eset = self._get(set_id)
        index = eset.next_index()
        if index is None:
            raise RequestError(f"every electrode of set {set_id} is inserted")
        return await self._svc.submit_target(
            "robot",
            eset.targets_mm[index],
            eset.entries_mm[index],
            None,
            actor,
            electrode=eset.name(index),
        )

    def mark_inserted(self, name: str) -> None:
        set_id, _, n = name.partition("/")
        eset = self.sets.get(set_id)
        if eset is not None and n.isdigit() and int(n) - 1 not in eset.inserted:
            eset.inserted.append(int(n) - 1)

    def _get(self, set_id: str) -> ElectrodeSet:
        try:
            return self.sets[set_id]
        except KeyError:
            raise RequestError(f"no electrode set {set_id!r}") from None

    def as_list(self) -> list[dict[str, Any]]:
        return [s.as_dict() for s in self.sets.values()]
