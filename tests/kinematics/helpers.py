"""Request generators for the kinematics tests (built by FK, independent of the IK)."""

from __future__ import annotations

import numpy as np

from needled.kinematics.ik import ClosedFormIK

ACT = ("Joint_0", "Joint_1_1", "Joint_1_2", "Joint_3_1")


def passive_consistent(ik: ClosedFormIK, j: dict[str, float]) -> dict[str, float]:
    """Bottom middle slider where the needle puts it (same cross-line coordinate as the top
    guide); the guides' positions do not depend on the tilts."""
    g = ik.geo
    v = g.top_v0_m + g.s_y_top * j["Joint_3_1"]
    return {**j, "Joint_3_2": g.s_y_bot * (v - g.bot_v0_m)}


def random_line(ik: ClosedFormIK, rng: np.random.Generator, depth_frac: float | None = None):  # type: ignore[no-untyped-def]
    """Random in-limit actuated joints → (joints, entry_mm, target_mm) via Pinocchio FK."""
    lo, hi = ik.geo.lower, ik.geo.upper
    j = {k: float(rng.uniform(lo[k], hi[k])) for k in ACT}
    p = ik.model.needle_points_m(ik.model.q_from_joints(passive_consistent(ik, j)))
    a, b = p["top_guide"], p["bottom_guide"]
    d = (b - a) / np.linalg.norm(b - a)
    skin = a + d * (a[2] / -d[2])
    room = min(ik.cfg.max_insertion_mm * 1e-3, ik.geo.needle_length_m - np.linalg.norm(skin - a))
    f = rng.uniform(0, 1) if depth_frac is None else depth_frac
    target = skin + d * room * f
    return j, skin * 1e3, target * 1e3
