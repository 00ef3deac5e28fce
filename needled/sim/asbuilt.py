"""The robot and camera AS BUILT (``[sim.build]``): drawn once per simulated robot from its
seed, from the nominal URDF, motor layout and camera the daemon also reads.

- the URDF with every joint origin off (printed links), every moving joint's axis tilted,
  every marker disc displaced and tilted on its holder (hand-glued), and a yaw joint under
  each coupled carriage (its two racks' motors disagree -> it skews, it is not their mean);
- each motor's rack pitch off by its own fraction, and optionally one joint's travel short;
- the camera's true focal lengths, principal point and lens distortion, which differ from
  what it reports.

The simulator renders, steps and scores this robot. Nothing here is handed to the daemon:
it sees only pixels and serial bytes (the control channel's ``build`` op exposes it as
truth, for benches, as ``truth`` exposes the motors).
"""

from __future__ import annotations

import logging
import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from needled.kinematics.lsq import gauss_newton
from needled.sim.lens import Lens
from needled.sim.settings import SimBuildConfig, SimCameraConfig
from needled.vision.markers import MARKER_PREFIX

log = logging.getLogger("needled.sim")

SKEW_SUFFIX = "__skew"
# Frames of the needle's guides and the needle's slides (URDF names the kinematics also
# uses); the tips are not physical parts and are never perturbed.
TOP_GUIDE, BOTTOM_GUIDE, TIP_TOP = "top_guide", "bottom_guide", "needle_tip_1"
ACTUATED_SLIDE_TOP, ACTUATED_SLIDE_BOTTOM = "Joint_4_1", "Joint_4_2"
# The top chain's passive tilt and the hand's insertion along the needle: the needle-hub
# marker rides both.
TILT_TOP, INSERTION_TOP = "Joint_2_1", ACTUATED_SLIDE_TOP
# The needle's play where it rides the top carriage (across it: x, y; turned about x, y),
# between the carriage and its insertion slide: the needle is one straight part through both
# guide holes, with their clearance, and what it carries (the hub marker) rides that line,
# not the slide's axis, which an as-built guide hole sits a few tenths of a mm off.
NEEDLE_PLAY = tuple(f"{INSERTION_TOP}__play_{a}" for a in ("x", "y", "rx", "ry"))
# The needle turned about its own axis (the slide's) as the hand holds it: its hub marker
# goes round the needle with it.
NEEDLE_ROLL = f"{INSERTION_TOP}__roll"


@dataclass(frozen=True)
class ChannelLayout:
    """One valve channel of the nominal design: its joint and how many motors it drives."""

    joint: str
    motors: int


@dataclass(frozen=True)
class AsBuilt:
    """One drawn robot: its URDF text, per-motor pitch scale, skew joints, short travel and
    true lens. ``offsets`` records every draw (for the ``build`` truth op)."""

    urdf_text: str
    pitch_scale: tuple[tuple[float, ...], ...]
    skew_joints: dict[int, str]
    rack_separation_m: float
    upper_stop_frac: dict[int, float]
    lens: Lens
    offsets: dict[str, Any] = field(default_factory=dict)
    board_print_scale: float = 1.0

    def skews(self, motor_positions: Sequence[Sequence[float]]) -> dict[str, float]:
        """Yaw (rad) of each coupled carriage from its motors' true positions (m)."""
        out: dict[str, float] = {}
        for ch, name in self.skew_joints.items():
            a, b = motor_positions[ch][0], motor_positions[ch][1]
            out[name] = math.atan2(a - b, self.rack_separation_m)
        return out


def _vec(text: str | None, default: str = "0 0 0") -> NDArray[np.float64]:
    return np.array([float(v) for v in (text or default).split()], dtype=np.float64)


def _fmt(v: NDArray[np.float64]) -> str:
    return " ".join(repr(float(x)) for x in v)


def _tilt(axis: NDArray[np.float64], sigma_rad: float, rng: np.random.Generator) -> NDArray:
    """``axis`` tilted by a random small rotation (two perpendicular components)."""
    a = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    t = a + sigma_rad * (rng.standard_normal() * e1 + rng.standard_normal() * e2)
    return np.asarray(t / np.linalg.norm(t), dtype=np.float64)


def perturb_urdf(
    urdf_text: str,
    cfg: SimBuildConfig,
    rng: np.random.Generator,
    coupled_joints: Sequence[str],
    needle_rng: np.random.Generator | None = None,
) -> tuple[str, dict[str, Any]]:
    """The as-built URDF and what was drawn for each joint (mm, deg). Parts on the needle
    (its hub marker) draw from ``needle_rng`` when given: the needle is not the robot's
    part, and the robot a seed draws stays the one it drew before the needle had any."""
    root = ET.fromstring(urdf_text)
    drawn: dict[str, Any] = {}
    slides = (ACTUATED_SLIDE_TOP, ACTUATED_SLIDE_BOTTOM)
    needle_links = {
        str(j.find("child").get("link"))  # type: ignore[union-attr]
        for j in root.findall("joint")
        if j.get("name") in slides and j.find("child") is not None
    }
    for joint in root.findall("joint"):
        name = joint.get("name", "")
        child = joint.find("child")
        child_link = child.get("link", "") if child is not None else ""
        if child_link.startswith("needle_tip"):
            continue  # the tip is where the hand pushes the needle to, not a printed part
        parent = joint.find("parent")
        on_needle = parent is not None and parent.get("link", "") in needle_links
        draw = needle_rng if on_needle and needle_rng is not None else rng
        origin = joint.find("origin")
        if origin is None:
            origin = ET.SubElement(joint, "origin", {"xyz": "0 0 0"})
        marker = child_link.startswith(MARKER_PREFIX)
        sigma_m = (cfg.marker_offset_mm if marker else cfg.joint_origin_mm) / 1000.0
        sigma_rad = math.radians(cfg.marker_tilt_deg if marker else cfg.joint_origin_deg)
        d_xyz = draw.standard_normal(3) * sigma_m
        d_rpy = draw.standard_normal(3) * sigma_rad
        origin.set("xyz", _fmt(_vec(origin.get("xyz")) + d_xyz))
        origin.set("rpy", _fmt(_vec(origin.get("rpy")) + d_rpy))
        entry: dict[str, Any] = {
            "origin_offset_mm": [float(v * 1000.0) for v in d_xyz],
            "origin_rpy_deg": [math.degrees(float(v)) for v in d_rpy],
        }
        axis = joint.find("axis")
        if joint.get("type") in ("revolute", "prismatic", "continuous") and axis is not None:
            nominal = _vec(axis.get("xyz"), "1 0 0")
            tilted = _tilt(nominal, math.radians(cfg.joint_axis_tilt_deg), draw)
            axis.set("xyz", _fmt(tilted))
            cos = float(np.clip(tilted @ (nominal / np.linalg.norm(nominal)), -1.0, 1.0))
            entry["axis_tilt_deg"] = math.degrees(math.acos(cos))
        drawn[name] = entry
    for name in coupled_joints:
        _insert_skew_joint(root, name)
    _insert_needle_play(root)
    return ET.tostring(root, encoding="unicode"), drawn


def _insert_needle_play(root: ET.Element) -> None:
    """Put the needle's play joints (:data:`NEEDLE_PLAY`, all at zero: the design's needle)
    between the top carriage and the needle's insertion slide, then its roll about the
    slide's own axis (:data:`NEEDLE_ROLL`: the slide's origin moves onto it)."""
    slide = next((j for j in root.findall("joint") if j.get("name") == INSERTION_TOP), None)
    parent = slide.find("parent") if slide is not None else None
    if slide is None or parent is None:
        return  # a URDF without the top chain's slide: no needle to hold
    link = parent.get("link", "")
    axes = ("1 0 0", "0 1 0", "1 0 0", "0 1 0")
    kinds = ("prismatic", "prismatic", "revolute", "revolute")
    for name, axis, kind in zip(NEEDLE_PLAY, axes, kinds, strict=True):
        ET.SubElement(root, "link", {"name": name + "_link"})
        joint = ET.SubElement(root, "joint", {"name": name, "type": kind})
        ET.SubElement(joint, "parent", {"link": link})
        ET.SubElement(joint, "child", {"link": name + "_link"})
        ET.SubElement(joint, "origin", {"xyz": "0 0 0"})
        ET.SubElement(joint, "axis", {"xyz": axis})
        ET.SubElement(
            joint, "limit", {"lower": "-0.1", "upper": "0.1", "effort": "0", "velocity": "1"}
        )
        link = name + "_link"
    origin = slide.find("origin")
    slide_axis = slide.find("axis")
    roll = ET.SubElement(root, "joint", {"name": NEEDLE_ROLL, "type": "revolute"})
    ET.SubElement(roll, "parent", {"link": link})
    ET.SubElement(roll, "child", {"link": NEEDLE_ROLL + "_link"})
    ET.SubElement(
        roll,
        "origin",
        {
            "xyz": origin.get("xyz", "0 0 0") if origin is not None else "0 0 0",
            "rpy": origin.get("rpy", "0 0 0") if origin is not None else "0 0 0",
        },
    )
    along = slide_axis.get("xyz", "1 0 0") if slide_axis is not None else "1 0 0"
    ET.SubElement(roll, "axis", {"xyz": along})
    ET.SubElement(roll, "limit", {"lower": "-4", "upper": "4", "effort": "0", "velocity": "1"})
    ET.SubElement(root, "link", {"name": NEEDLE_ROLL + "_link"})
    parent.set("link", NEEDLE_ROLL + "_link")
    if origin is not None:
        origin.set("xyz", "0 0 0")
        origin.set("rpy", "0 0 0")


def _insert_skew_joint(root: ET.Element, joint_name: str) -> None:
    """Put a yaw joint ``<joint>__skew`` (axis z of the carriage) between a coupled joint
    and its carriage: the carriage yaws when its two racks disagree."""
    joint = next((j for j in root.findall("joint") if j.get("name") == joint_name), None)
    if joint is None or joint.find("child") is None:
        raise ValueError(f"as-built URDF: no joint {joint_name!r} to skew")
    child = joint.find("child")
    assert child is not None
    carriage = child.get("link", "")
    mount = carriage + SKEW_SUFFIX
    child.set("link", mount)
    ET.SubElement(root, "link", {"name": mount})
    skew = ET.SubElement(root, "joint", {"name": joint_name + SKEW_SUFFIX, "type": "revolute"})
    ET.SubElement(skew, "parent", {"link": mount})
    ET.SubElement(skew, "child", {"link": carriage})
    ET.SubElement(skew, "origin", {"xyz": "0 0 0"})
    ET.SubElement(skew, "axis", {"xyz": "0 0 1"})
    ET.SubElement(skew, "limit", {"lower": "-0.3", "upper": "0.3", "effort": "0", "velocity": "1"})


def draw_as_built(
    cfg: SimBuildConfig,
    camera: SimCameraConfig,
    urdf_text: str,
    layout: Sequence[ChannelLayout],
    rng: np.random.Generator,
    needle_rng: np.random.Generator | None = None,
) -> AsBuilt:
    """Draw one robot. With ``cfg.enabled`` false it is the nominal robot exactly (the URDF
    as given, no skew, exact pitch, a camera that reports its own optics)."""
    reported = Lens(camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px, camera.distortion)
    if not cfg.enabled:
        root = ET.fromstring(urdf_text)
        _insert_needle_play(root)  # the design's parts, and its needle's clearance
        return AsBuilt(
            ET.tostring(root, encoding="unicode"),
            tuple((1.0,) * c.motors for c in layout),
            {},
            1.0,
            {},
            reported,
            {},
        )
    coupled = [c.joint for c in layout if c.motors == 2]
    text, joints = perturb_urdf(urdf_text, cfg, rng, coupled, needle_rng)
    pitch = tuple(
        tuple(float(1.0 + cfg.step_pitch_frac * rng.standard_normal()) for _ in range(c.motors))
        for c in layout
    )
    short = {
        ch: cfg.short_travel_frac
        for ch, c in enumerate(layout)
        if cfg.short_travel_joint and c.joint == cfg.short_travel_joint
    }
    if cfg.short_travel_joint and not short:
        raise ValueError(f"[sim.build] short_travel_joint {cfg.short_travel_joint!r}: no motor")
    f = 1.0 + cfg.focal_frac * rng.standard_normal()
    k = np.array(camera.distortion, dtype=np.float64)
    k += rng.standard_normal(5) * np.array(
        [cfg.distortion_k1, cfg.distortion_k2, cfg.distortion_p, cfg.distortion_p, 0.0]
    )
    # Focal error common to both axes (the lens), plus a tenth of it per axis (pixel aspect).
    lens = Lens(
        camera.fx_px * f * (1.0 + 0.1 * cfg.focal_frac * rng.standard_normal()),
        camera.fy_px * f * (1.0 + 0.1 * cfg.focal_frac * rng.standard_normal()),
        camera.cx_px + cfg.principal_point_px * rng.standard_normal(),
        camera.cy_px + cfg.principal_point_px * rng.standard_normal(),
        (float(k[0]), float(k[1]), float(k[2]), float(k[3]), float(k[4])),
    )
    skews = {ch: c.joint + SKEW_SUFFIX for ch, c in enumerate(layout) if c.motors == 2}
    board_scale = float(1.0 + cfg.board_print_scale_frac * rng.standard_normal())
    offsets = {
        "joints": joints,
        "pitch_scale": [list(p) for p in pitch],
        "short_travel": {layout[ch].joint: frac for ch, frac in short.items()},
        "camera_true": lens.to_dict(),
        "camera_reported": reported.to_dict(),
        "board_print_scale": board_scale,
    }
    return AsBuilt(
        text,
        pitch,
        skews,
        cfg.coupled_rack_separation_mm / 1000.0,
        short,
        lens,
        offsets,
        board_scale,
    )


class TrueNeedleLine:
    """Where the needle really lies on the as-built robot: through the top guide along the
    top carriage's slide, and through the bottom guide, whose passive tilt and slider (and
    the top's tilt) settle where a straight needle fits both guides best."""

    PASSIVE = (TILT_TOP, "Joint_2_2", "Joint_3_2")

    def __init__(self, urdf_text: str) -> None:
        self.model = pin.buildModelFromXML(urdf_text)
        self._data = self.model.createData()
        self._top = self.model.getFrameId(TOP_GUIDE)
        self._bottom = self.model.getFrameId(BOTTOM_GUIDE)

    def _q(self, joints: Mapping[str, float]) -> NDArray[np.float64]:
        q = pin.neutral(self.model)
        for name, value in joints.items():
            jid = self.model.getJointId(name)
            if jid < self.model.njoints:
                q[self.model.idx_qs[jid]] = value
        return q

    def _points(self, joints: Mapping[str, float]) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """(top guide, bottom guide, top slide direction, bottom slide direction), m."""
        m, d = self.model, self._data
        q = self._q(joints)
        pin.framesForwardKinematics(m, d, q)
        top = d.oMf[self._top].translation.copy()
        bottom = d.oMf[self._bottom].translation.copy()
        directions = []
        for slide in (ACTUATED_SLIDE_TOP, ACTUATED_SLIDE_BOTTOM):
            # The slide's world direction: how its joint frame moves per metre of travel.
            jid = m.getJointId(slide)
            at = d.oMi[jid].translation.copy()
            q2 = q.copy()
            q2[m.idx_qs[jid]] += 0.05
            pin.forwardKinematics(m, d, q2)
            v = d.oMi[jid].translation - at
            directions.append(v / np.linalg.norm(v))
            pin.forwardKinematics(m, d, q)
        return top, bottom, directions[0], directions[1]

    def guides_m(
        self, actuated: Mapping[str, float], start: Mapping[str, float]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Top and bottom guide points (m) at the true actuated joints (and skews), the
        passive joints solved from ``start`` (the plan's values are a good start)."""
        top, bottom, _ = self.settle(actuated, start)
        return top, bottom

    def settle(
        self, actuated: Mapping[str, float], start: Mapping[str, float]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], dict[str, float]]:
        """The guide points (m) and the passive joints where the needle settles."""

        def residual(x: NDArray[np.float64]) -> NDArray[np.float64]:
            joints = {**actuated, **dict(zip(self.PASSIVE, x, strict=True))}
            top, bottom, d_top, d_bottom = self._points(joints)
            gap = bottom - top
            perp = gap - (gap @ d_top) * d_top
            # The needle must pass both holes (mm matter); the slides' directions agree to
            # what the parts' play allows (1 mrad weighed as 0.01 mm).
            return np.concatenate([perp * 1e3, np.cross(d_top, d_bottom) * 10.0])

        x0 = np.array([float(start.get(j, 0.0)) for j in self.PASSIVE])
        x = gauss_newton(residual, x0)
        if x is None:
            # Not converged from this start (not seen: the plan's joints are a close one).
            # scipy's trust region then, imported here, not at the simulator's start
            # (0.6 s of it); the first such import holds this loop as long.
            from scipy.optimize import least_squares

            log.warning("needle settling fell back to least_squares", extra={"start": start})
            x = least_squares(residual, x0, xtol=1e-12, ftol=1e-12, gtol=1e-12).x
        passive = {j: float(v) for j, v in zip(self.PASSIVE, x, strict=True)}
        top, bottom, _, _ = self._points({**actuated, **passive})
        return top, bottom, passive

    def needle_joints(
        self,
        joints: Mapping[str, float],
        top_m: NDArray[np.float64],
        axis: NDArray[np.float64],
        roll_rad: float = 0.0,
    ) -> tuple[dict[str, float], float, float]:
        """The top chain's needle placed on the needle's real line (through ``top_m`` along
        unit ``axis``, tip-wards, m) at ``joints`` (passive ones settled), turned ``roll_rad``
        about its axis: its play joints (and roll), and its insertion joint as a linear map
        of the push from ``top_m`` (q at no push, q per metre of push), so the drawn needle
        and its hub marker ride that line."""
        m, d = self.model, self._data
        if not all(m.getJointId(j) < m.njoints for j in (*NEEDLE_PLAY, NEEDLE_ROLL)):
            return {}, *self.insertion_map(joints)
        joints = {**joints, NEEDLE_ROLL: roll_rad}
        helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(axis, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        slide = m.getJointId(INSERTION_TOP)
        tip = m.getFrameId(TIP_TOP)

        def residual(x: NDArray[np.float64]) -> NDArray[np.float64]:
            q = self._q({**joints, **dict(zip(NEEDLE_PLAY, x, strict=True))})
            pin.framesForwardKinematics(m, d, q)
            at = d.oMf[tip].translation.copy()
            q[m.idx_qs[slide]] += 0.01
            pin.framesForwardKinematics(m, d, q)
            direction = (d.oMf[tip].translation - at) / 0.01
            off = at - top_m
            # The tip's path (the slide's, through the tip) is the line: a point of it on
            # the line across it (mm), its direction along it (mrad).
            return np.array(
                [off @ e1 * 1e3, off @ e2 * 1e3, direction @ e1 * 1e3, direction @ e2 * 1e3]
            )

        x = gauss_newton(residual, np.zeros(4))
        if x is None:
            raise ValueError("the needle's play does not reach its line")
        play = {j: float(v) for j, v in zip(NEEDLE_PLAY, x, strict=True)}
        play[NEEDLE_ROLL] = roll_rad
        q0, per_m = self.insertion_map({**joints, **play}, top_m, axis)
        return play, q0, per_m

    def insertion_map(
        self,
        joints: Mapping[str, float],
        top_m: NDArray[np.float64] | None = None,
        axis: NDArray[np.float64] | None = None,
    ) -> tuple[float, float]:
        """The top chain's insertion joint as a linear map of the push from the top guide
        (or from ``top_m`` along ``axis``) to the tip at ``joints`` (the needle-hub marker
        rides the joint): (q at no push, q per metre of push)."""
        m, d = self.model, self._data
        tip = m.getFrameId(TIP_TOP)
        reach = []
        for q_ins in (0.0, 0.01):
            q = self._q({**joints, ACTUATED_SLIDE_TOP: q_ins})
            pin.framesForwardKinematics(m, d, q)
            if top_m is None or axis is None:
                gap = d.oMf[tip].translation - d.oMf[self._top].translation
                reach.append(float(np.linalg.norm(gap)))
            else:
                reach.append(float((d.oMf[tip].translation - top_m) @ axis))
        per_m = (reach[1] - reach[0]) / 0.01  # ~ +1: the slide runs along the needle
        if abs(per_m) < 0.5:
            raise ValueError(f"{ACTUATED_SLIDE_TOP} does not run along the needle")
        return -reach[0] / per_m, 1.0 / per_m
