"""Constants of the two-chain needle robot, derived from the loaded Pinocchio model.

Nothing here is a dimension typed in code: every number comes from forward kinematics of
the model at zero and at small joint displacements (axes, offsets, guide heights, needle
length from its collision cylinder). The closed-form solver works for the whole family of
designs with this structure (any heights, offsets, limits, axis signs); a URDF outside it
raises :class:`UnsupportedGeometry` and only the numerical solver applies.

Coordinates: the platform frame at angle ``psi`` is the robot frame rotated about the
Joint_0 axis (through ``centre_xy_m``); ``u`` is along the Joint_1_1 axis, ``v = z × u``,
``w`` is height above the skin plane (robot z). All lengths in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from needled.kinematics.model import BOTTOM_GUIDE, TIP_1, TIP_2, TOP_GUIDE, RobotModel

#: Joint names of the two-chain design, by role.
ROLES = {
    "rot": "Joint_0",
    "x_top": "Joint_1_1",
    "tilt_top": "Joint_2_1",
    "y_top": "Joint_3_1",
    "ins_top": "Joint_4_1",
    "x_bot": "Joint_1_2",
    "tilt_bot": "Joint_2_2",
    "y_bot": "Joint_3_2",
    "ins_bot": "Joint_4_2",
}
ACTUATED = ("Joint_0", "Joint_1_1", "Joint_1_2", "Joint_3_1")
_TOL = 1e-9


class UnsupportedGeometry(ValueError):
    """The URDF is not of the two-chain family the closed-form solver covers."""


@dataclass(frozen=True)
class NeedleGeometry:
    """Derived constants (metres, radians, unit signs ±1)."""

    centre_xy_m: tuple[float, float]  # Joint_0 axis position in the robot frame
    s_rot: float  # Joint_0 axis = s_rot * z
    u_angle0_rad: float  # angle of the u axis (Joint_1_1 direction) at Joint_0 = 0
    top_u0_m: float  # top guide at zero, platform coordinates
    top_v0_m: float
    top_height_m: float  # top guide height above the skin plane
    bot_u0_m: float
    bot_v0_m: float
    bot_height_m: float
    s_x_bot: float  # Joint_1_2 axis = s_x_bot * u
    s_y_top: float  # Joint_3_1 axis = s_y_top * v
    s_y_bot: float
    s_tilt_top: float  # Joint_2_1 axis = s_tilt_top * v
    s_tilt_bot: float
    s_ins_top: float  # Joint_4_1 axis = s_ins_top * (needle direction, tip-wards)
    s_ins_bot: float
    tip_dist_top_m: float  # top guide -> tip of chain 1 at Joint_4_1 = 0
    tip_dist_bot_m: float
    needle_length_m: float
    lower: dict[str, float]
    upper: dict[str, float]


def _fk(model: RobotModel, data: pin.Data, q: np.ndarray, frame: str) -> pin.SE3:
    pin.forwardKinematics(model.model, data, q)
    return pin.updateFramePlacement(model.model, data, model.model.getFrameId(frame)).copy()


def _joint_axis(model: RobotModel, data: pin.Data, name: str) -> tuple[np.ndarray, np.ndarray]:
    """World axis direction and a point on it at q = 0, by finite displacement."""
    jid = model.model.getJointId(name)
    q0 = model.neutral_q()
    pin.forwardKinematics(model.model, data, q0)
    m0 = data.oMi[jid].copy()
    q1 = q0.copy()
    delta = 0.1
    q1[model.joints[name].index_q] = delta
    pin.forwardKinematics(model.model, data, q1)
    m1 = data.oMi[jid].copy()
    if model.joints[name].kind == "prismatic":
        axis = (m1.translation - m0.translation) / delta
    else:
        axis = pin.log3(m1.rotation @ m0.rotation.T) / delta
    return axis / np.linalg.norm(axis), m0.translation.copy()


def _sign(a: np.ndarray, b: np.ndarray, what: str) -> float:
    c = float(a @ b)
    if abs(abs(c) - 1.0) > 1e-9:
        raise UnsupportedGeometry(f"{what}: axis not parallel to the expected direction")
    return 1.0 if c > 0 else -1.0


def derive_geometry(model: RobotModel) -> NeedleGeometry:
    """Derive every closed-form constant from ``model``; raise if the structure differs."""
    for role, name in ROLES.items():
        if name not in model.joints:
            raise UnsupportedGeometry(f"joint {name} ({role}) missing")
    data = model.new_data()
    z = np.array([0.0, 0.0, 1.0])
    a_rot, c_rot = _joint_axis(model, data, "Joint_0")
    s_rot = _sign(a_rot, z, "Joint_0")
    u, _ = _joint_axis(model, data, "Joint_1_1")
    if abs(u[2]) > _TOL:
        raise UnsupportedGeometry("Joint_1_1 axis is not horizontal")
    v = np.cross(z, u)
    q0 = model.neutral_q()
    g1 = _fk(model, data, q0, TOP_GUIDE).translation
    g2 = _fk(model, data, q0, BOTTOM_GUIDE).translation
    t1 = _fk(model, data, q0, TIP_1).translation
    t2 = _fk(model, data, q0, TIP_2).translation
    down = -z
    for g, t, what in ((g1, t1, "chain 1"), (g2, t2, "chain 2")):
        d = t - g
        if np.linalg.norm(np.cross(d, down)) > _TOL or d @ down <= 0:
            raise UnsupportedGeometry(f"{what}: needle not vertical below its guide at zero")
    # The guides must sit on their tilt axes, else tilting would move them.
    for name, g in (("Joint_2_1", g1), ("Joint_2_2", g2)):
        a, p = _joint_axis(model, data, name)
        if np.linalg.norm(np.cross(a, g - p)) > 1e-9:
            raise UnsupportedGeometry(f"{name}: guide not on the tilt axis")
    cxy = c_rot[:2]

    def plat(p: np.ndarray) -> tuple[float, float]:
        r = p.copy()
        r[:2] -= cxy
        return float(r @ u), float(r @ v)

    tu, tv = plat(g1)
    bu, bv = plat(g2)
    try:
        length = model.needle_length_m()
    except ValueError as exc:
        raise UnsupportedGeometry(str(exc)) from None
    names = list(model.joints)
    return NeedleGeometry(
        centre_xy_m=(float(cxy[0]), float(cxy[1])),
        s_rot=s_rot,
        u_angle0_rad=math.atan2(u[1], u[0]),
        top_u0_m=tu,
        top_v0_m=tv,
        top_height_m=float(g1[2]),
        bot_u0_m=bu,
        bot_v0_m=bv,
        bot_height_m=float(g2[2]),
        s_x_bot=_sign(_joint_axis(model, data, "Joint_1_2")[0], u, "Joint_1_2"),
        s_y_top=_sign(_joint_axis(model, data, "Joint_3_1")[0], v, "Joint_3_1"),
        s_y_bot=_sign(_joint_axis(model, data, "Joint_3_2")[0], v, "Joint_3_2"),
        s_tilt_top=_sign(_joint_axis(model, data, "Joint_2_1")[0], v, "Joint_2_1"),
        s_tilt_bot=_sign(_joint_axis(model, data, "Joint_2_2")[0], v, "Joint_2_2"),
        s_ins_top=_sign(_joint_axis(model, data, "Joint_4_1")[0], down, "Joint_4_1"),
        s_ins_bot=_sign(_joint_axis(model, data, "Joint_4_2")[0], down, "Joint_4_2"),
        tip_dist_top_m=float(np.linalg.norm(t1 - g1)),
        tip_dist_bot_m=float(np.linalg.norm(t2 - g2)),
        needle_length_m=length,
        lower={n: model.joints[n].lower for n in names},
        upper={n: model.joints[n].upper for n in names},
    )
