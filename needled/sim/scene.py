"""Robot body primitives from the URDF for the simulated camera (seen from above).

Each non-marker ``box`` or ``cylinder`` visual becomes its top face (a convex polygon in
its link frame); rendering draws those faces far-to-near. Marker discs are handled
separately (``markers.py``). Metres, robot frame.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from needled.vision.markers import MARKER_PREFIX, MarkerModel, _materials, _rpy_xyz


@dataclass(frozen=True)
class BodyFace:
    """A top face: corner points in the frame of ``frame_id`` (N x 3, m), RGB 0-1."""

    frame_id: int
    points_frame_m: NDArray[np.float64]
    rgb: tuple[float, float, float]


def body_faces(markers: MarkerModel, urdf_text: str) -> list[BodyFace]:
    root = ET.fromstring(urdf_text)
    mats = _materials(root)
    faces: list[BodyFace] = []
    for link in root.findall("link"):
        name = link.get("name", "")
        if name.startswith(MARKER_PREFIX) or not markers.model.existFrame(name):
            continue
        fid = markers.model.getFrameId(name)
        for visual in link.findall("visual"):
            T = _rpy_xyz(visual.find("origin"))
            box = visual.find("geometry/box")
            cyl = visual.find("geometry/cylinder")
            if box is not None:
                sx, sy, sz = (float(v) / 2 for v in box.get("size", "0 0 0").split())
                local = np.array([[sx, sy, sz], [-sx, sy, sz], [-sx, -sy, sz], [sx, -sy, sz]])
            elif cyl is not None:
                r = float(cyl.get("radius", "0"))
                h = float(cyl.get("length", "0")) / 2
                a = np.linspace(0, 2 * np.pi, 16, endpoint=False)
                local = np.stack([r * np.cos(a), r * np.sin(a), np.full_like(a, h)], axis=1)
            else:
                continue
            mat = visual.find("material")
            rgba = mats.get(mat.get("name", ""), (0.7, 0.7, 0.7, 1.0)) if mat is not None else None
            if mat is not None and mat.find("color") is not None:
                rgba = tuple(float(v) for v in mat.find("color").get("rgba", "").split())  # type: ignore[union-attr,assignment]
            rgb = (rgba or (0.7, 0.7, 0.7, 1.0))[:3]
            pts = (T.rotation @ local.T).T + T.translation
            faces.append(BodyFace(fid, pts, (rgb[0], rgb[1], rgb[2])))
    return faces


def face_points_robot(
    markers: MarkerModel, faces: list[BodyFace], joints: Mapping[str, float]
) -> list[NDArray[np.float64]]:
    """Every face's corner points in the robot frame at ``joints`` (m)."""
    model = markers.model
    data = model.createData()
    pin.framesForwardKinematics(model, data, markers.q_of(joints))
    out = []
    for f in faces:
        T = data.oMf[f.frame_id]
        out.append((T.rotation @ f.points_frame_m.T).T + T.translation)
    return out
