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


def outline(
    plate: BasePlate, spacing_m: float, clear_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Points along the outline of the union of the plate's faces (not where two faces
    meet), ``spacing_m`` apart and at least ``clear_m`` from a face's corner (a corner's
    image mixes two edges), and each one's outward direction in the plate's plane (away
    from the plate): (N x 3, robot frame, m), (N x 3, unit). ``plate``: unshrunk faces."""
    e1, e2 = across(plate.normal)
    flat = [np.stack([f @ e1, f @ e2], axis=1) for f in plate.faces_m]
    points, outward = [], []
    for face, f2 in zip(plate.faces_m, flat, strict=True):
        centre = f2.mean(axis=0)
        for k in range(len(face)):
            a, b = face[k], face[(k + 1) % len(face)]
            length = float(np.linalg.norm(b - a))
            along = (b - a) / length
            out3 = np.cross(along, plate.normal)
            if (out3 @ e1, out3 @ e2) @ (f2[k] - centre) < 0:
                out3 = -out3
            n = int((length - 2.0 * clear_m) // spacing_m) + 1
            if n <= 0:
                continue
            for s in (
                clear_m + spacing_m * np.arange(n) + 0.5 * ((length - 2 * clear_m) % spacing_m)
            ):
                p = a + s * along
                probe = p + 1e-3 * out3
                if not any(_inside(np.array([probe @ e1, probe @ e2]), g) for g in flat):
                    points.append(p)
                    outward.append(out3)
    return np.array(points).reshape(-1, 3), np.array(outward).reshape(-1, 3)


def _inside(p: NDArray[np.float64], poly: NDArray[np.float64]) -> bool:
    """Whether 2-D point ``p`` is inside the convex polygon ``poly`` (K x 2, either turn)."""
    edges = np.roll(poly, -1, axis=0) - poly
    cross = edges[:, 0] * (p[1] - poly[:, 1]) - edges[:, 1] * (p[0] - poly[:, 0])
    return bool(np.all(cross >= 0) or np.all(cross <= 0))


def across(n: NDArray[np.float64]) -> NDArray[np.float64]:
    """Two unit vectors across the unit vector ``n``, each across the other (2 x 3)."""
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(n, e1)])
