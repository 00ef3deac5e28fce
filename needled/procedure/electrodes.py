"""Multi-electrode IRE: a set of 2-6 electrodes laid out around a target, positioned one after
another; each inserted electrode is let go of by the guides and stays in the patient, where
it is an obstacle to every later plan and move (needled/kinematics/obstacles.py).

Layout: the electrodes' tips lie on a regular polygon (``pair``: two points) of the given
side (spacing) around the set's centre, in the plane across the set's axis, or in a ``row``
of 2-6 the spacing apart (along the robot's y unless turned: the guide carriages' travel,
the one direction this robot's frame can follow an electrode it left in), or are given one
by one. The axis is the entry-to-centre line when an entry is given, else the line the
planner chooses for the centre. Electrodes are parallel to the axis, or lean towards it by
``convergence_deg`` (their lines meet beyond the tips).

What is in the patient is journaled (``electrode.left_in``, ``electrode.removed_all``) and
read back at start: a restart does not forget an electrode. While any is in, nothing sweeps
the frame through its travel (calibration, identification): only checked moves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from needled.journal import Journal
from needled.kinematics.obstacles import Electrode

PATTERN_SIZES = {"pair": 2, "triangle": 3, "square": 4, "pentagon": 5, "hexagon": 6}
ENTRY_BACK_MM = 50.0  # an electrode's entry point: this far back up its line from the tip
MIN_SPACING_MM, MAX_SPACING_MM = 10.0, 20.0


def layout(
    centre_mm: np.ndarray,
    axis: np.ndarray,
    count: int,
    spacing_mm: float,
    convergence_deg: float = 0.0,
    orientation_deg: float = 0.0,
    row: bool = False,
    along: np.ndarray | None = None,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(tip, entry) of each electrode of a regular-polygon set, or of a ``row`` (robot
    frame, mm), turned ``orientation_deg`` about the axis from ``along`` (default the
    robot's y) across it."""
    if not 2 <= count <= 6:
        raise ValueError("a set has 2 to 6 electrodes")
    down = axis / np.linalg.norm(axis)  # from entry towards the tip
    # u: ``along`` across the axis (where the guide carriages travel), v: across both.
    y = np.array([0.0, 1.0, 0.0]) if along is None else np.asarray(along, dtype=float)
    u = y - (y @ down) * down
    if np.linalg.norm(u) < 1e-6:
        raise ValueError("the set's axis may not run along its reference direction")
    u /= np.linalg.norm(u)
    v = np.cross(down, u)
    turn = math.radians(orientation_deg)
    u, v = math.cos(turn) * u + math.sin(turn) * v, -math.sin(turn) * u + math.cos(turn) * v
    radius = spacing_mm / (2.0 * math.sin(math.pi / count))  # side = spacing
    out = []
    for k in range(count):
        if row:  # in a line along u, centred, first at the +u end
            offset = ((count - 1) / 2.0 - k) * spacing_mm * u
        else:
            a = 2.0 * math.pi * k / count
            offset = radius * (math.cos(a) * u + math.sin(a) * v)
        tip = centre_mm + offset
        # Leaning in: the entry moves outwards, so the lines converge below the tips.
        lean = math.tan(math.radians(convergence_deg)) * ENTRY_BACK_MM
        norm = float(np.linalg.norm(offset))
        outward = offset / norm if norm > 1e-9 else np.zeros(3)  # a row's middle: upright
        entry = tip - ENTRY_BACK_MM * down + lean * outward
        out.append((tip, entry))
    return out


def spacings_mm(tips: list[np.ndarray]) -> list[float]:
    """Each electrode's distance to its nearest neighbour (mm)."""
    pts = np.asarray(tips)
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
    np.fill_diagonal(d, np.inf)
    return [float(x) for x in d.min(axis=1)]


@dataclass
class ElectrodeSet:
    set_id: str
    frame: str
    targets_mm: list[tuple[float, float, float]]  # robot frame
    entries_mm: list[tuple[float, float, float]]
    spacing_mm: float | None
    convergence_deg: float
    active_tip_mm: float
    pattern: str
    inserted: list[int] = field(default_factory=list)  # electrode indices, in order

    def next_index(self) -> int | None:
        left = [i for i in range(len(self.targets_mm)) if i not in self.inserted]
        return left[0] if left else None

    def name(self, index: int) -> str:
        return f"{self.set_id}/{index + 1}"

    def as_dict(self) -> dict[str, Any]:
        return {
            "set_id": self.set_id,
            "frame": self.frame,
            "pattern": self.pattern,
            "spacing_mm": self.spacing_mm,
            "convergence_deg": self.convergence_deg,
            "active_tip_mm": self.active_tip_mm,
            "electrodes": [
                {
                    "name": self.name(i),
                    "target_robot_mm": list(t),
                    "entry_robot_mm": list(e),
                    "inserted": i in self.inserted,
                }
                for i, (t, e) in enumerate(zip(self.targets_mm, self.entries_mm, strict=True))
            ],
        }


class InPatient:
    """The electrodes in the patient, as the journal has them."""

    def __init__(self, journal: Journal) -> None:
        self._journal = journal
        self.electrodes: list[Electrode] = []
        # The one just let go of: the guides that held it may start inside its clearance.
        self.departing: str | None = None

    async def restore(self) -> None:
        """Read back what a previous run left in (every left_in since the last removed_all)."""
        records = await self._journal.query(kind="electrode", limit=100_000)
        kept: list[Electrode] = []
        for r in records:
            if r.kind == "electrode.removed_all":
                kept = []
            elif r.kind == "electrode.left_in":
                p = r.payload
                kept.append(Electrode(p["name"], tuple(p["tip_mm"]), tuple(p["up_mm"])))
        self.electrodes = kept
        self.departing = None

    async def left_in(self, electrode: Electrode, details: dict[str, Any]) -> None:
        await self._journal.append(
            "electrode.left_in",
            {
                "name": electrode.name,
                "tip_mm": list(electrode.tip_mm),
                "up_mm": list(electrode.up_mm),
                **details,
            },
        )
        self.electrodes.append(electrode)
        self.departing = electrode.name

    async def removed_all(self, actor: str) -> int:
        n = len(self.electrodes)
        await self._journal.append(
            "electrode.removed_all",
            {"actor": actor, "names": [e.name for e in self.electrodes]},
        )
        self.electrodes = []
        self.departing = None
        return n

    def as_list(self) -> list[dict[str, Any]]:
        return [
            {"name": e.name, "tip_mm": list(e.tip_mm), "up_mm": list(e.up_mm)}
            for e in self.electrodes
        ]
