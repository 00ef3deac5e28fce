"""Where the needle lies for given joint values: its two guide points and the push from the
top guide to the tip, from the URDF model (Pinocchio FK) and the closed form's geometry."""

from __future__ import annotations

import numpy as np

from needled.kinematics.service import Kinematics


class NeedleLine:
    """Where the needle lies for given joint values, from the URDF model."""

    def __init__(self, kinematics: Kinematics) -> None:
        self._kin = kinematics

    def line_mm(self, joints: dict[str, float]) -> tuple[np.ndarray, np.ndarray] | None:
        """Top and bottom guide points (robot frame, mm) of the needle at ``joints``; the
        passive bottom slider is solved when not given."""
        model, ik = self._kin.model, self._kin.ik
        if model is None or ik is None:
            return None
        g = ik.geo
        full = dict(joints)
        if "Joint_3_2" not in full and "Joint_3_1" in full:
            # The passive bottom slider follows the needle's lateral offset from the top.
            lateral_m = g.s_y_top * full["Joint_3_1"] + g.top_v0_m
            full["Joint_3_2"] = g.s_y_bot * (lateral_m - g.bot_v0_m)
        pts = model.needle_points_m(model.q_from_joints(full))
        return pts["top_guide"] * 1e3, pts["bottom_guide"] * 1e3

    def top_to_tip_m(self, joints: dict[str, float]) -> float:
        model = self._kin.model
        assert model is not None
        pts = model.needle_points_m(model.q_from_joints(joints))
        return float(np.linalg.norm(pts["needle_tip_1"] - pts["top_guide"]))

    def held_line_mm(
        self, joints: dict[str, float], planned: dict[str, float]
    ) -> tuple[np.ndarray, np.ndarray]:
        """The guide points where the actuated ``joints`` really are (measured, or true in
        simulation): passive joints from the plan, the bottom slider moved from the plan's
        as the middle slider moved (the design's ratio: the plan's own already holds what
        the closed form does not, an identified needle's lean included)."""
        passive = dict(planned)
        ik = self._kin.ik
        if ik is not None and "Joint_3_2" in planned and "Joint_3_1" in joints:
            moved_m = joints["Joint_3_1"] - planned.get("Joint_3_1", joints["Joint_3_1"])
            passive["Joint_3_2"] = planned["Joint_3_2"] + ik.geo.s_y_bot * ik.geo.s_y_top * moved_m
        else:
            passive.pop("Joint_3_2", None)  # solved by the closed form from the rest
        line = self.line_mm({**passive, **joints})
        assert line is not None
        return line
