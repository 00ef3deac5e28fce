"""Needle vs robot-frame collision from the URDF collision primitives (coal via Pinocchio).

The needle passes through holes in the two guide holders (the links carrying the insertion
joints), so those pairs touch by design and are excluded; every other link of the frame is
checked against the needle. The check reuses a ``pin.Data`` on which forward kinematics has
already run, so it adds only the geometry update and the narrow phase.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from needled.kinematics.model import RobotModel


@dataclass(frozen=True)
class Contact:
    """A needle/frame contact: the two geometry names and the penetration depth (mm)."""

    needle: str
    other: str
    penetration_mm: float


class NeedleCollision:
    """Collision pairs: needle geometry × frame geometry, minus the guide holders."""

    def __init__(self, model: RobotModel, insertion_joints: tuple[str, ...]) -> None:
        self.model = model
        gm = model.collision_model.copy()
        pm = model.model
        ins_ids = {pm.getJointId(n) for n in insertion_joints}
        holder_ids = {pm.parents[j] for j in ins_ids}
        needle_geoms = [i for i, o in enumerate(gm.geometryObjects) if o.parentJoint in ins_ids]
        others = [
            i
            for i, o in enumerate(gm.geometryObjects)
            if o.parentJoint not in ins_ids and o.parentJoint not in holder_ids
        ]
        for i in needle_geoms:
            for j in others:
                gm.addCollisionPair(pin.CollisionPair(i, j))
        self.geom_model = gm
        self.pair_count = len(gm.collisionPairs)
        self.needle_geometry = tuple(gm.geometryObjects[i].name for i in needle_geoms)

    def new_data(self) -> pin.GeometryData:
        gd = pin.GeometryData(self.geom_model)
        for req in gd.collisionRequests:
            req.enable_contact = True
        return gd

    def check(self, data: pin.Data, gdata: pin.GeometryData) -> Contact | None:
        """First contact for the configuration whose FK is in ``data`` (None = free)."""
        if self.pair_count == 0:
            return None
        pin.updateGeometryPlacements(self.model.model, data, self.geom_model, gdata)
        if not pin.computeCollisions(self.geom_model, gdata, True):
            return None
        for k, res in enumerate(gdata.collisionResults):
            if res.isCollision():
                pair = self.geom_model.collisionPairs[k]
                depth = res.getContact(0).penetration_depth if res.numContacts() else float("nan")
                return Contact(
                    needle=self.geom_model.geometryObjects[pair.first].name,
                    other=self.geom_model.geometryObjects[pair.second].name,
                    penetration_mm=abs(float(depth)) * 1000.0,
                )
        return None

    def check_q(self, q: np.ndarray, data: pin.Data, gdata: pin.GeometryData) -> Contact | None:
        """Forward kinematics at ``q`` then :meth:`check`."""
        pin.forwardKinematics(self.model.model, data, q)
        return self.check(data, gdata)
