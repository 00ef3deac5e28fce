"""The simulated needle: where the tip really is during and after a hand insertion.

The needle (< 3 mm) runs through two 3 mm guide holes, so it can sit anywhere within the
holes' clearance: the real line is the nominal one with each guide point displaced by up to
``clearance_mm_per_guide`` perpendicular to it (uniform over the disc). The clinician loads
it with its tip on the skin and pushes it, at ``hand_speed_mm_s``, to the planned depth with
a small error along the needle. Metres, robot frame, monotonic seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from needled.settings_base import Section

Vec = NDArray[np.float64]

#: In the camera's truth beside the joints: 1 while a needle is in the guides, 0 with none
#: (the renderer draws no needle and no hub marker then).
NEEDLE_IN_GUIDES = "needle_in_guides"


class SimNeedleConfig(Section):
    """``[sim.needle]``: needle play in the guides and the hand-insertion depth error."""

    clearance_mm_per_guide: float = Field(default=0.25, ge=0.0, le=3.0)
    insertion_depth_error_std_mm: float = Field(default=0.1, ge=0.0, le=10.0)
    # A clinician's steady push through tissue (and pull out). "Complete" confirmed before
    # the hand arrives finishes the push at once: the clinician says it is done.
    hand_speed_mm_s: float = Field(default=10.0, gt=0.0, le=1000.0)


def _disc_offset(axis: Vec, radius_m: float, rng: np.random.Generator) -> Vec:
    """A point uniform over the disc of ``radius_m`` perpendicular to unit ``axis``."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    r = radius_m * np.sqrt(rng.random())
    phi = rng.random() * 2.0 * np.pi
    return np.asarray(r * (np.cos(phi) * e1 + np.sin(phi) * e2), dtype=np.float64)


@dataclass
class HeldNeedle:
    """A needle in the guides: its real line, and the hand pushing it along it."""

    top_m: Vec  # where the needle really passes the top guide
    axis: Vec  # unit, tip-wards
    skin_push_m: float  # push from the top guide that puts the tip on the skin (z = 0)
    goal_push_m: float  # where the hand stops: the planned push, off by the hand's error
    speed_m_s: float
    from_push_m: float
    from_s: float
    to_push_m: float

    def push_m(self, now_s: float) -> float:
        """The push from the top guide (m) at ``now_s``: from where the hand began toward
        where it is going, at its speed."""
        span = self.to_push_m - self.from_push_m
        moved = min(abs(span), max(0.0, now_s - self.from_s) * self.speed_m_s)
        return self.from_push_m + (moved if span >= 0 else -moved)

    def move_to(self, push_m: float, now_s: float) -> None:
        self.from_push_m, self.from_s, self.to_push_m = self.push_m(now_s), now_s, push_m

    def tip_m(self, now_s: float) -> Vec:
        return np.asarray(self.top_m + self.push_m(now_s) * self.axis, dtype=np.float64)


class SimNeedle:
    def __init__(self, cfg: SimNeedleConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self._rng = rng
        self.held: HeldNeedle | None = None

    def load(
        self, top_guide_m: Vec, bottom_guide_m: Vec, top_to_tip_m: float, now_s: float
    ) -> HeldNeedle:
        """The clinician puts a needle through the guides, its tip on the skin, and starts
        pushing it ``top_to_tip_m`` past the top guide (m)."""
        top = np.asarray(top_guide_m, dtype=np.float64)
        bottom = np.asarray(bottom_guide_m, dtype=np.float64)
        axis = bottom - top
        length = float(np.linalg.norm(axis))
        if length <= 0.0:
            raise ValueError("the guides coincide: no needle line")
        axis /= length
        c = self.cfg.clearance_mm_per_guide / 1000.0
        real_top = top + _disc_offset(axis, c, self._rng)
        real_bottom = bottom + _disc_offset(axis, c, self._rng)
        real_axis = real_bottom - real_top
        real_axis /= np.linalg.norm(real_axis)
        if real_axis[2] >= 0.0:
            raise ValueError("the needle line does not point into the patient")
        depth = top_to_tip_m + self._rng.normal(0.0, self.cfg.insertion_depth_error_std_mm / 1e3)
        skin = float(real_top[2] / -real_axis[2])
        speed = self.cfg.hand_speed_mm_s / 1000.0
        self.held = HeldNeedle(real_top, real_axis, skin, depth, speed, skin, now_s, depth)
        return self.held

    def finish(self, now_s: float) -> Vec:
        """The clinician confirms the push complete: the hand is where it was going."""
        held = self._holding()
        held.from_push_m = held.to_push_m = held.goal_push_m
        held.from_s = now_s
        return held.tip_m(now_s)

    def withdraw(self, now_s: float) -> None:
        """The hand pulls the needle back until its tip leaves the skin."""
        held = self._holding()
        held.move_to(held.skin_push_m, now_s)

    def unload(self) -> None:
        self.held = None

    def _holding(self) -> HeldNeedle:
        if self.held is None:
            raise ValueError("no needle in the guides")
        return self.held

    def insert(self, top_guide_m: Vec, bottom_guide_m: Vec, top_to_tip_m: float) -> Vec:
        """True tip after pushing the needle ``top_to_tip_m`` past the top guide (m), at once."""
        self.load(top_guide_m, bottom_guide_m, top_to_tip_m, 0.0)
        return self.finish(0.0)
