"""Electrodes left in the patient are obstacles: no configuration of the robot, and no move,
may bring its frame, guides or needle within a clearance of one (coal, through Pinocchio).

An electrode is a capsule of the needle's radius from its tip up its line, as long as the
needle: above the skin it stands in the robot's workspace. The check is a distance, not a
contact: a part that passes 1 mm from an electrode is refused when the clearance is 3 mm.

The electrode just let go of is still inside the guides that held it: the guides open and
move away from it. So the parts that held it (the guide carriages and the needle) may start
within the clearance of that one electrode, provided each step of the move takes them
farther from it, until they are clear; from then on it is an obstacle like any other.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from needled.kinematics.model import RobotModel

Point = tuple[float, float, float]
# How much closer a holder may seem to come to the electrode it let go of between two
# configurations of a move and still count as drawing away (m).
_NOISE_M = 1e-4


@dataclass(frozen=True)
class Electrode:
    """One electrode in the patient (robot frame, mm): its tip, and a point up its line."""

    name: str
    tip_mm: Point
    up_mm: Point


@dataclass(frozen=True)
class Clash:
    part: str  # the robot's collision geometry
    electrode: str
    distance_mm: float  # negative: into it
    clearance_mm: float
    at_fraction: float  # along the move: 0 where it starts, 1 where it ends

    def describe(self) -> str:
        where = (
            "at the plan" if self.at_fraction >= 1.0 else f"{self.at_fraction:.0%} into the move"
        )
        return (
            f"{self.part} would pass {max(self.distance_mm, 0.0):.1f} mm from electrode "
            f"{self.electrode} {where} (clearance {self.clearance_mm:.1f} mm)"
        )


class ObstacleField:
    """The robot's collision model with the electrodes in the patient added to it."""

    def __init__(
        self,
        model: RobotModel,
        electrodes: Sequence[Electrode],
        clearance_mm: float,
        holders: frozenset[str],
    ) -> None:
        """``holders``: the parts that hold the needle (exempt, while they draw away, from
        the electrode just let go of)."""
        self.model = model
        self.electrodes = tuple(electrodes)
        self.clearance_m = clearance_mm / 1000.0
        radius_m, length_m = _needle_shape_m(model)
        gm = model.collision_model.copy()
        gm.removeAllCollisionPairs()  # only ours: their results are read by index
        robot = list(range(len(gm.geometryObjects)))
        self._part_names = [gm.geometryObjects[i].name for i in robot]
        self._holder = [gm.geometryObjects[i].name in holders for i in robot]
        self._pairs: list[tuple[int, int]] = []  # (electrode index, robot geometry index)
        for k, e in enumerate(self.electrodes):
            tip = np.asarray(e.tip_mm) / 1000.0
            up = np.asarray(e.up_mm) / 1000.0 - tip
            axis = up / np.linalg.norm(up)
            centre = tip + axis * (length_m / 2.0)
            rot = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), axis).matrix()
            obj = pin.GeometryObject(
                f"electrode {e.name}",
                0,
                0,
                pin.SE3(rot, centre),
                coal.Capsule(radius_m, length_m),
            )
            gid = gm.addGeometryObject(obj)
            for i in robot:
                gm.addCollisionPair(pin.CollisionPair(i, gid))
                self._pairs.append((k, i))
        self.geom_model = gm
        self._gdata = pin.GeometryData(gm)
        self._data = model.new_data()

    def pairs(self) -> list[tuple[str, str]]:
        """(electrode, robot part) of each distance :meth:`distances_m` returns."""
        return [(self.electrodes[k].name, self._part_names[i]) for k, i in self._pairs]

    def distances_m(self, q: np.ndarray) -> np.ndarray:
        """Distance (m) of each (electrode, robot part) pair at ``q``; negative inside."""
        if not self._pairs:
            return np.zeros(0)
        pin.forwardKinematics(self.model.model, self._data, q)
        pin.updateGeometryPlacements(self.model.model, self._data, self.geom_model, self._gdata)
        pin.computeDistances(self.geom_model, self._gdata)
        return np.array([r.min_distance for r in self._gdata.distanceResults])

    def check_path(self, qs: Sequence[np.ndarray], departing: str | None = None) -> Clash | None:
        """The first clash along the configurations ``qs`` (a move's, start to end), or
        None. ``departing``: the electrode just let go of, which the parts that held it may
        start inside of (see the module's docstring)."""
        if not self._pairs or not qs:
            return None
        escaping = np.array(
            [self._holder[i] and self.electrodes[k].name == departing for k, i in self._pairs]
        )
        previous: np.ndarray | None = None
        for n, q in enumerate(qs):
            d = self.distances_m(q)
            close = d < self.clearance_m
            # A holder may stay close to the electrode it let go of only while it draws away.
            # (Within _NOISE_M: the penetration of overlapping shapes is an estimate that
            # wavers by micrometres from one configuration to the next.)
            drawing_away = escaping if previous is None else escaping & (d >= previous - _NOISE_M)
            bad = close & ~drawing_away
            escaping = escaping & close  # once clear, an obstacle like the others
            previous = d
            if bad.any():
                j = int(np.argmin(np.where(bad, d, np.inf)))
                k, i = self._pairs[j]
                return Clash(
                    self._part_names[i],
                    self.electrodes[k].name,
                    float(d[j]) * 1000.0,
                    self.clearance_m * 1000.0,
                    1.0 if len(qs) == 1 else n / (len(qs) - 1),
                )
        return None


def _needle_shape_m(model: RobotModel) -> tuple[float, float]:
    """The needle's radius and length (m): its cylinder in the URDF (an electrode is one)."""
    jid = model.model.frames[model.model.getFrameId("needle_tip_1")].parentJoint
    for obj in model.collision_model.geometryObjects:
        if obj.parentJoint == jid and hasattr(obj.geometry, "halfLength"):
            return float(obj.geometry.radius), 2.0 * float(obj.geometry.halfLength)
    raise ValueError(f"{model.urdf_path}: no needle cylinder on the chain-1 insertion link")
