"""Marker geometry from the URDF and its placement at a joint configuration.

Each marker is a URDF link ``marker_<name>`` with one cylinder visual (a flat disc facing its
+z) and a material colour. The visible face centre is the visual origin moved by half the
cylinder length along the visual's z. Positions are metres in the robot (URDF world) frame.
Nothing here duplicates geometry: radius, colour, pose all come from the URDF.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

MARKER_PREFIX = "marker_"


@dataclass(frozen=True)
class MarkerPose:
    """A marker disc: face centre and unit normal (robot frame, m), radius (m), RGBA 0-1."""

    name: str
    centre_m: NDArray[np.float64]
    normal: NDArray[np.float64]
    radius_m: float
    rgba: tuple[float, float, float, float]
    x_axis: NDArray[np.float64] | None = None  # in-plane orientation (for ArUco squares)


@dataclass(frozen=True)
class MarkerSpec:
    """What the URDF says about one marker, independent of the joint configuration."""

    name: str
    frame_id: int
    radius_m: float
    rgba: tuple[float, float, float, float]
    T_frame_face: pin.SE3


def _rpy_xyz(origin: ET.Element | None) -> pin.SE3:
    if origin is None:
        return pin.SE3.Identity()
    xyz = [float(v) for v in origin.get("xyz", "0 0 0").split()]
    rpy = [float(v) for v in origin.get("rpy", "0 0 0").split()]
    return pin.SE3(pin.rpy.rpyToMatrix(*rpy), np.array(xyz))


def _materials(root: ET.Element) -> dict[str, tuple[float, float, float, float]]:
    out: dict[str, tuple[float, float, float, float]] = {}
    for mat in root.findall("material"):
        colour = mat.find("color")
        if colour is not None and mat.get("name"):
            r, g, b, a = (float(v) for v in colour.get("rgba", "0 0 0 1").split())
            out[str(mat.get("name"))] = (r, g, b, a)
    return out


def parse_marker_visuals(
    urdf_text: str,
) -> dict[str, tuple[float, tuple[float, float, float, float], pin.SE3]]:
    """Marker name -> (radius m, rgba, T_link_face) for every ``marker_*`` link."""
    root = ET.fromstring(urdf_text)
    global_mats = _materials(root)
    found: dict[str, tuple[float, tuple[float, float, float, float], pin.SE3]] = {}
    for link in root.findall("link"):
        lname = link.get("name", "")
        if not lname.startswith(MARKER_PREFIX):
            continue
        for visual in link.findall("visual"):
            cyl = visual.find("geometry/cylinder")
            if cyl is None:
                continue
            radius = float(cyl.get("radius", "nan"))
            length = float(cyl.get("length", "0"))
            mat = visual.find("material")
            rgba: tuple[float, float, float, float] | None = None
            if mat is not None:
                colour = mat.find("color")
                if colour is not None:
                    r, g, b, a = (float(v) for v in colour.get("rgba", "").split())
                    rgba = (r, g, b, a)
                else:
                    rgba = global_mats.get(mat.get("name", ""))
            if rgba is None or not math.isfinite(radius) or radius <= 0:
                raise ValueError(f"URDF link {lname}: marker needs a cylinder radius and colour")
            T_link_visual = _rpy_xyz(visual.find("origin"))
            T_visual_face = pin.SE3(np.eye(3), np.array([0.0, 0.0, length / 2.0]))
            found[lname[len(MARKER_PREFIX) :]] = (radius, rgba, T_link_visual * T_visual_face)
            break
    return found


class MarkerModel:
    """Immutable marker geometry over a Pinocchio model, with its own scratch data.

    Not thread-safe (it owns one ``pin.Data``): give each thread its own instance
    (``copy()``).
    """

    def __init__(
        self,
        model: pin.Model,
        urdf_text: str,
        specs: tuple[MarkerSpec, ...] | None = None,
        position_sigma_mm: Mapping[str, float] | None = None,
        residual_sigma_mm: Mapping[str, float] | None = None,
    ) -> None:
        """``position_sigma_mm``: how well each marker's place is known (identification);
        markers not named use the measurement config's default. ``residual_sigma_mm``: how
        far the identified model put each marker from where the camera saw it in the
        identification's sweep (mm per axis; ``JointReading.drift_sigma``)."""
        self.model = model
        self.position_sigma_mm = dict(position_sigma_mm or {})
        self.residual_sigma_mm = dict(residual_sigma_mm or {})
        self.urdf_text = urdf_text
        self._data = model.createData()
        if specs is None:
            found = []
            for name, (radius, rgba, T_face) in sorted(parse_marker_visuals(urdf_text).items()):
                link = MARKER_PREFIX + name
                if not model.existFrame(link):
                    raise ValueError(f"URDF marker link {link} is not a frame of the model")
                found.append(MarkerSpec(name, model.getFrameId(link), radius, rgba, T_face))
            specs = tuple(found)
        if not specs:
            raise ValueError("the URDF has no marker_* links with a cylinder visual")
        self.specs: tuple[MarkerSpec, ...] = specs

    @classmethod
    def from_urdf(cls, path: str | Path) -> MarkerModel:
        text = Path(path).read_text()
        return cls(pin.buildModelFromXML(text), text)

    @classmethod
    def from_robot_model(cls, robot: Any) -> MarkerModel:
        """From the kinematics ``RobotModel`` (its markers' frame origin is the face centre)."""
        offsets = getattr(robot, "marker_offsets_m", {})
        specs = tuple(
            MarkerSpec(
                name,
                robot.model.getFrameId(m.frame),
                float(m.radius_m),
                tuple(m.rgba),
                pin.SE3(np.eye(3), np.asarray(offsets.get(name, np.zeros(3)), dtype=float)),
            )
            for name, m in sorted(robot.markers.items())
        )
        sigma = getattr(robot, "marker_sigma_mm", {})
        residual = getattr(robot, "marker_residual_mm", {})
        return cls(robot.model, Path(robot.urdf_path).read_text(), specs, sigma, residual)

    def copy(self) -> MarkerModel:
        """Same geometry, own scratch data (for another thread)."""
        return MarkerModel(
            self.model, self.urdf_text, self.specs, self.position_sigma_mm, self.residual_sigma_mm
        )

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.specs)

    def spec(self, name: str) -> MarkerSpec:
        for s in self.specs:
            if s.name == name:
                return s
        raise KeyError(name)

    def joint_names(self) -> list[str]:
        return [str(n) for n in self.model.names[1:]]

    def joint_range(self, joint: str) -> tuple[float, float]:
        """(lower, upper) of a 1-DOF joint, m or rad."""
        jid = self.model.getJointId(joint)
        if jid >= self.model.njoints:
            raise KeyError(joint)
        iq = self.model.idx_qs[jid]
        return float(self.model.lowerPositionLimit[iq]), float(self.model.upperPositionLimit[iq])

    def is_revolute(self, joint: str) -> bool:
        # Pinocchio names revolute joints JointModelR* (RX, RZ, RevoluteUnaligned, RUBZ...).
        jid = self.model.getJointId(joint)
        return str(self.model.joints[jid].shortname()).startswith("JointModelR")

    def q_of(self, joints: Mapping[str, float]) -> NDArray[np.float64]:
        """Configuration vector from joint name -> value (m or rad); others at neutral."""
        q = pin.neutral(self.model)
        for name, value in joints.items():
            jid = self.model.getJointId(name)
            if jid >= self.model.njoints:
                raise KeyError(f"unknown joint {name!r}")
            q[self.model.idx_qs[jid]] = value
        return q

    def poses(self, joints: Mapping[str, float] | NDArray[np.float64]) -> list[MarkerPose]:
        """Every marker's face centre and normal at ``joints`` (robot frame)."""
        q = joints if isinstance(joints, np.ndarray) else self.q_of(joints)
        pin.forwardKinematics(self.model, self._data, q)
        out = []
        for s in self.specs:
            T = pin.updateFramePlacement(self.model, self._data, s.frame_id) * s.T_frame_face
            out.append(
                MarkerPose(
                    s.name,
                    T.translation.copy(),
                    T.rotation[:, 2].copy(),
                    s.radius_m,
                    s.rgba,
                    T.rotation[:, 0].copy(),
                )
            )
        return out

    def centres_m(self, joints: Mapping[str, float] | NDArray[np.float64]) -> dict[str, NDArray]:
        return {p.name: p.centre_m for p in self.poses(joints)}


def poses_by_name(poses: Sequence[MarkerPose]) -> dict[str, MarkerPose]:
    return {p.name: p for p in poses}
