"""The robot model: the URDF loaded with Pinocchio, FK of both chains, camera markers.

Frames and units: the robot frame is the URDF's ``base_link`` (origin on the Joint_0 axis at
the base's underside = the skin plane z = 0, z up). Internally everything is SI as in the URDF
(metres, radians); joint configurations are ``dict[joint name, value]`` in those units or a
Pinocchio ``q`` vector. Functions whose result is Cartesian say their unit in their name.

``RobotModel.load`` is the only place that reads a file. Everything else a solver needs
(guide heights, axis positions and directions, offsets, needle length, limits) is derived
from the loaded model in :mod:`needled.kinematics.geometry`, so a different URDF changes the
answers without code changes.
"""

from __future__ import annotations

import copy
import math
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from needled.kinematics.settings import KinematicsConfig

#: Names of the frames every needled robot must provide.
TOP_GUIDE = "top_guide"
BOTTOM_GUIDE = "bottom_guide"
TIP_1 = "needle_tip_1"
TIP_2 = "needle_tip_2"
MARKER_PREFIX = "marker_"

#: Default URDF shipped with the repository.
DEFAULT_URDF = Path(__file__).resolve().parents[2] / "urdf" / "needle_robot.urdf"


@dataclass(frozen=True)
class MarkerSpec:
    """A camera marker as described by the URDF: a flat disc facing +z of its frame.

    ``frame`` is the Pinocchio frame name (``marker_*``); its origin is the centre of the
    disc's top face. ``parent_link`` is the link it is fixed to (its placement depends only
    on the joints above that link).
    """

    name: str
    frame: str
    parent_link: str
    radius_m: float
    colour: str
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class JointInfo:
    """One 1-DoF joint of the model: name, kind and limits in URDF units (m or rad)."""

    name: str
    kind: str  # "revolute" | "prismatic"
    index_q: int
    lower: float
    upper: float


class RobotModel:
    """Immutable robot description: Pinocchio model + geometry models + markers.

    Create with :meth:`load`. Scratch data (``pin.Data``) is never shared: callers create
    their own with :meth:`new_data`, so each thread or solver owns its buffers.
    """

    def __init__(
        self,
        urdf_path: Path,
        model: pin.Model,
        collision_model: pin.GeometryModel,
        visual_model: pin.GeometryModel,
        markers: dict[str, MarkerSpec],
    ) -> None:
        self.urdf_path = urdf_path
        self.model = model
        self.collision_model = collision_model
        self.visual_model = visual_model
        self.markers = markers
        # Identified corrections (``identified``): marker offsets in their own frames (m)
        # and how well each marker's place is known (mm, 1 sigma).
        self.marker_offsets_m: dict[str, np.ndarray] = {}
        self.marker_sigma_mm: dict[str, float] = {}
        # How far the identified model put each marker from where the camera saw it in the
        # identification's sweep (mm per axis): what a count-to-camera check must allow.
        self.marker_residual_mm: dict[str, float] = {}
        # The actuated joints' identified origin rotations (rotation vectors, rad) and the
        # model as the URDF gives it (the closed form's design: it needs parallel axes).
        self.origin_rotations_rad: dict[str, np.ndarray] = {}
        self.design: RobotModel = self
        self.joints: dict[str, JointInfo] = {}
        for jid in range(1, model.njoints):
            jm = model.joints[jid]
            if jm.nq != 1:
                raise ValueError(f"{urdf_path}: joint {model.names[jid]} is not 1-DoF")
            short = jm.shortname()
            kind = "revolute" if "Revolute" in short or short.startswith("JointModelR") else ""
            if "Prismatic" in short or short.startswith("JointModelP"):
                kind = "prismatic"
            if not kind:
                raise ValueError(f"{urdf_path}: joint {model.names[jid]} type {short}")
            self.joints[model.names[jid]] = JointInfo(
                name=model.names[jid],
                kind=kind,
                index_q=jm.idx_q,
                lower=float(model.lowerPositionLimit[jm.idx_q]),
                upper=float(model.upperPositionLimit[jm.idx_q]),
            )
        self._data = model.createData()

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, urdf_path: str | Path = DEFAULT_URDF) -> RobotModel:
        """Read and parse ``urdf_path`` (the only I/O of this module)."""
        path = Path(urdf_path)
        if not path.is_file():
            raise FileNotFoundError(f"URDF not found: {path}")
        model = pin.buildModelFromUrdf(str(path))
        collision = pin.buildGeomFromUrdf(model, str(path), pin.COLLISION)
        visual = pin.buildGeomFromUrdf(model, str(path), pin.VISUAL)
        for name in (TOP_GUIDE, BOTTOM_GUIDE, TIP_1, TIP_2):
            if not model.existFrame(name):
                raise ValueError(f"{path}: required frame {name!r} missing")
        markers = _read_markers(path, model, visual)
        return cls(path, model, collision, visual, markers)

    def identified(self, ident: Any) -> RobotModel:
        """This model with an identification's marker places and origins: each identified
        joint's placement on its parent becomes ``placement * SE3(exp(rotation), shift)``
        (what the fit turned and, a revolute joint's, shifted), so everything it carries
        (markers, guides, collision shapes) moves with it. ``design`` stays the URDF as
        given."""
        out = copy.copy(self)
        fixes = {j: o for j, o in getattr(ident, "origins", {}).items() if j in self.joints}
        origins = {j: np.asarray(o.rotation_rad, dtype=float) for j, o in fixes.items()}
        line = getattr(ident, "needle_line", None)
        if origins or line is not None:
            model = pin.Model(self.model)
            for j, o in fixes.items():
                jid = model.getJointId(j)
                shift_m = np.asarray(getattr(o, "shift_mm", (0.0, 0.0, 0.0)), dtype=float) / 1000.0
                model.jointPlacements[jid] = model.jointPlacements[jid] * pin.SE3(
                    pin.exp3(origins[j]), shift_m
                )
            if line is not None:
                move_guide_holes(
                    model,
                    self.model,
                    self.insertion_joints(),
                    line.top_mm,
                    line.bottom_mm,
                    line.turn_rad,
                )
            out.model = model
            out._data = model.createData()
        out.origin_rotations_rad = origins
        out.marker_offsets_m = {
            n: np.asarray(m.offset_mm, dtype=float) / 1000.0
            for n, m in ident.markers.items()
            if n in self.markers
        }
        out.marker_sigma_mm = {
            n: float(np.sqrt(np.mean(np.square(m.std_mm))))
            for n, m in ident.markers.items()
            if n in self.markers
        }
        # The fit's RMS is of 3D distances: per axis, over sqrt(3).
        residual = getattr(ident, "fit", {}).get("per_marker_rms_mm", {})
        out.marker_residual_mm = {
            n: float(v) / math.sqrt(3.0)
            for n, v in residual.items()
            if n in ident.markers and isinstance(v, int | float) and math.isfinite(v) and v >= 0
        }
        return out

    # ------------------------------------------------------------------ helpers
    def new_data(self) -> pin.Data:
        """Fresh scratch buffers for this model (one per thread / solver)."""
        return self.model.createData()

    def neutral_q(self) -> np.ndarray:
        """All joints at zero (the needle vertical through the origin)."""
        return np.zeros(self.model.nq)

    def q_from_joints(self, joints: dict[str, float], base: np.ndarray | None = None) -> np.ndarray:
        """Pinocchio ``q`` from joint values (SI); joints not named keep ``base`` (or 0)."""
        q = np.zeros(self.model.nq) if base is None else np.array(base, dtype=float)
        for name, value in joints.items():
            try:
                q[self.joints[name].index_q] = value
            except KeyError:
                raise KeyError(f"unknown joint {name!r}") from None
        return q

    def joints_from_q(self, q: np.ndarray) -> dict[str, float]:
        """Joint values (SI) by name from a ``q`` vector."""
        return {n: float(q[j.index_q]) for n, j in self.joints.items()}

    def frame_positions_m(
        self, q: np.ndarray, frames: tuple[str, ...], data: pin.Data | None = None
    ) -> dict[str, np.ndarray]:
        """Positions of named frames in the robot frame (m) at configuration ``q``."""
        d = self._data if data is None else data
        pin.forwardKinematics(self.model, d, q)
        out: dict[str, np.ndarray] = {}
        for name in frames:
            fid = self.model.getFrameId(name)
            out[name] = pin.updateFramePlacement(self.model, d, fid).translation.copy()
        return out

    def needle_points_m(self, q: np.ndarray, data: pin.Data | None = None) -> dict[str, np.ndarray]:
        """FK of both chains: top guide, bottom guide and both chains' needle tips (m)."""
        return self.frame_positions_m(q, (TOP_GUIDE, BOTTOM_GUIDE, TIP_1, TIP_2), data)

    def insertion_joints(self) -> tuple[str, str]:
        """The joints carrying the two tip frames (the needle's slide in each guide)."""
        pm = self.model
        a, b = (pm.names[pm.frames[pm.getFrameId(f)].parentJoint] for f in (TIP_1, TIP_2))
        return a, b

    def needle_length_m(self) -> float:
        """Needle length: the cylinder collision shape on chain 1's insertion link."""
        jid = self.model.frames[self.model.getFrameId(TIP_1)].parentJoint
        for obj in self.collision_model.geometryObjects:
            if obj.parentJoint == jid and hasattr(obj.geometry, "halfLength"):
                return 2.0 * float(obj.geometry.halfLength)
        raise ValueError(f"{self.urdf_path}: no needle cylinder on the chain-1 insertion link")

    def marker_positions_m(
        self, q: np.ndarray | dict[str, float], data: pin.Data | None = None
    ) -> dict[str, np.ndarray]:
        """Centre of every marker's top face in the robot frame (m), keyed by marker name
        (``"Joint_0"``, ``"Ref_1"``...). ``q`` is a ``q`` vector or a joint dict (missing
        joints at 0). Radius and colour are in :attr:`markers`."""
        qv = self.q_from_joints(q) if isinstance(q, dict) else np.asarray(q, dtype=float)
        frames = tuple(m.frame for m in self.markers.values())
        pos = self.frame_positions_m(qv, frames, data)
        return {name: pos[m.frame] for name, m in self.markers.items()}

    def markers_moved_by(self, joints: Iterable[str]) -> set[str]:
        """The markers whose centre moves with any of ``joints`` (numerically, at zero): the
        needle-hub marker moves with the hand's insertion, the Joint_3_1 marker does not
        move with the tilt whose axis it sits on."""
        q0 = self.q_from_joints({})
        p0 = self.marker_positions_m(q0)
        moved: set[str] = set()
        for j in joints:
            p1 = self.marker_positions_m(self.q_from_joints({j: 1e-3}))
            moved |= {n for n in p0 if float(np.linalg.norm(p1[n] - p0[n])) > 1e-9}
        return moved

    def marker_normals(
        self, q: np.ndarray | dict[str, float], data: pin.Data | None = None
    ) -> dict[str, np.ndarray]:
        """Unit normal (+z of the marker frame) of every marker disc in the robot frame."""
        qv = self.q_from_joints(q) if isinstance(q, dict) else np.asarray(q, dtype=float)
        d = self._data if data is None else data
        pin.forwardKinematics(self.model, d, qv)
        out = {}
        for name, m in self.markers.items():
            fid = self.model.getFrameId(m.frame)
            out[name] = pin.updateFramePlacement(self.model, d, fid).rotation[:, 2].copy()
        return out


def move_guide_holes(
    model: pin.Model,
    base: pin.Model,
    slides: tuple[str, str],
    top_mm: Sequence[float],
    bottom_mm: Sequence[float],
    turn_rad: float,
) -> None:
    """``model``'s guide holes, with the needle's slides through them (top chain's, bottom
    chain's), moved on their middle carriages as identified (``needle_line_fit.py``): each
    placement becomes ``SE3(turn about x, shift) * base's``."""
    turn = pin.exp3(np.array([turn_rad, 0.0, 0.0]))
    holes = zip(slides, (TOP_GUIDE, BOTTOM_GUIDE), (top_mm, bottom_mm), strict=True)
    for slide, guide, shift in holes:
        moved = pin.SE3(turn, np.asarray(shift, dtype=float) / 1000.0)
        jid = model.getJointId(slide)
        model.jointPlacements[jid] = moved * base.jointPlacements[jid]
        fid = model.getFrameId(guide)
        model.frames[fid].placement = moved * base.frames[fid].placement


def _read_markers(path: Path, model: pin.Model, visual: pin.GeometryModel) -> dict[str, MarkerSpec]:
    """Markers = links named ``marker_*`` with one cylinder visual and a named material.

    Pinocchio keeps the material colour but not its name, so the names come from the XML.
    """
    root = ET.parse(path).getroot()
    colours: dict[str, tuple[float, float, float, float]] = {}
    for mat in root.findall("material"):
        c = mat.find("color")
        if c is not None:
            vals = [float(v) for v in c.get("rgba", "").split()]
            colours[mat.get("name", "")] = (vals[0], vals[1], vals[2], vals[3])
    parents: dict[str, str] = {}
    for j in root.findall("joint"):
        child, parent = j.find("child"), j.find("parent")
        if child is not None and parent is not None:
            parents[child.get("link", "")] = parent.get("link", "")
    markers: dict[str, MarkerSpec] = {}
    for link in root.findall("link"):
        lname = link.get("name", "")
        if not lname.startswith(MARKER_PREFIX):
            continue
        vis = link.find("visual")
        cyl = vis.find("geometry/cylinder") if vis is not None else None
        vmat = vis.find("material") if vis is not None else None
        if cyl is None or vmat is None:
            raise ValueError(f"{path}: marker {lname} needs a cylinder visual and a material")
        cname = vmat.get("name", "")
        rgba = colours.get(cname)
        col = vmat.find("color")
        if col is not None:
            v = [float(x) for x in col.get("rgba", "").split()]
            rgba = (v[0], v[1], v[2], v[3])
        if rgba is None:
            raise ValueError(f"{path}: marker {lname} material {cname!r} has no colour")
        if not model.existFrame(lname):
            raise ValueError(f"{path}: marker frame {lname} not in the model")
        name = lname[len(MARKER_PREFIX) :]
        markers[name] = MarkerSpec(
            name=name,
            frame=lname,
            parent_link=parents.get(lname, ""),
            radius_m=float(cyl.get("radius", "nan")),
            colour=cname,
            rgba=rgba,
        )
    return markers


def resolve_urdf(cfg: KinematicsConfig, base_dir: Path | None) -> Path:
    """``urdf_path`` relative to the config file's folder; the shipped URDF as fallback
    only for the default value (a custom path that does not exist is an error)."""
    p = Path(cfg.urdf_path)
    if p.is_absolute():
        return p
    candidate = (base_dir or Path.cwd()) / p
    if candidate.exists() or cfg.urdf_path != KinematicsConfig().urdf_path:
        return candidate
    return DEFAULT_URDF
