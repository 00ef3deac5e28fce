"""The base plate's top faces, from the URDF: what the depth camera reads the base's tilt
from (needled/vision/baseplane.py). The boxes fixed to the base whose tops lie in one plane
(the largest such set by area: the plate, not a post or a holder on it)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from needled.kinematics.model import RobotModel


@dataclass(frozen=True)
class BasePlate:
    """Top faces (4 x 3 corners each, robot frame, m), each shrunk by the margin asked for,
    and their plane's upward unit normal."""

    faces_m: tuple[NDArray[np.float64], ...]
    normal: NDArray[np.float64]


def base_plate(model: RobotModel, margin_m: float) -> BasePlate | None:
    """The plate, its faces shrunk by ``margin_m`` each side (their edges mix the plate with
    what is beyond it); None where no box is fixed to the base."""
    planes: dict[tuple[float, ...], list[tuple[float, NDArray[np.float64]]]] = {}
    for obj in model.visual_model.geometryObjects:
        half = getattr(obj.geometry, "halfSide", None)
        if obj.parentJoint != 0 or half is None:
            continue
        hx, hy, hz = (float(v) for v in half)
        sx, sy = hx - margin_m, hy - margin_m
        if sx <= 0 or sy <= 0:
            continue
        place = obj.placement
        side = 1.0 if place.rotation[2, 2] >= 0 else -1.0  # the box's face towards the camera
        top = side * hz
        local = np.array([[sx, sy, top], [-sx, sy, top], [-sx, -sy, top], [sx, -sy, top]])
        corners = local @ place.rotation.T + place.translation
        up = side * place.rotation[:, 2]
        key = (*np.round(up, 6), round(float(up @ corners[0]), 6))
        planes.setdefault(key, []).append((4 * sx * sy, corners))
    if not planes:
        return None
    key = max(planes, key=lambda k: sum(a for a, _c in planes[k]))
    return BasePlate(tuple(c for _a, c in planes[key]), np.array(key[:3]))
