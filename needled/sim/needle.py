"""The simulated needle: where the tip really ends up after a hand insertion.

The needle (< 3 mm) runs through two 3 mm guide holes, so it can sit anywhere within the
holes' clearance: the real line is the nominal one with each guide point displaced by up to
``clearance_mm_per_guide`` perpendicular to it (uniform over the disc). The clinician then
pushes it to the planned depth with a small error along the needle. Metres, robot frame.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from needled.settings_base import Section

Vec = NDArray[np.float64]


class SimNeedleConfig(Section):
    """``[sim.needle]``: needle play in the guides and the hand-insertion depth error."""

    clearance_mm_per_guide: float = Field(default=0.25, ge=0.0, le=3.0)
    insertion_depth_error_std_mm: float = Field(default=0.1, ge=0.0, le=10.0)


def _disc_offset(axis: Vec, radius_m: float, rng: np.random.Generator) -> Vec:
    """A point uniform over the disc of ``radius_m`` perpendicular to unit ``axis``."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    r = radius_m * np.sqrt(rng.random())
    phi = rng.random() * 2.0 * np.pi
    return np.asarray(r * (np.cos(phi) * e1 + np.sin(phi) * e2), dtype=np.float64)


class SimNeedle:
    def __init__(self, cfg: SimNeedleConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self._rng = rng

    def insert(self, top_guide_m: Vec, bottom_guide_m: Vec, top_to_tip_m: float) -> Vec:
        """True tip after pushing the needle ``top_to_tip_m`` past the top guide (m)."""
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
        depth = top_to_tip_m + self._rng.normal(0.0, self.cfg.insertion_depth_error_std_mm / 1e3)
        return np.asarray(real_top + depth * real_axis, dtype=np.float64)
