"""Camera frames and intrinsics shared by every source, the renderer and the pipeline."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the colour image (pixels; distortion already removed)."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    def matrix(self) -> NDArray[np.float64]:
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]]
        )

    def to_dict(self) -> dict[str, float | int]:
        return {
            "width_px": self.width_px,
            "height_px": self.height_px,
            "fx_px": self.fx_px,
            "fy_px": self.fy_px,
            "cx_px": self.cx_px,
            "cy_px": self.cy_px,
        }

    @classmethod
    def from_dict(cls, d: dict[str, float | int]) -> Intrinsics:
        return cls(
            width_px=int(d["width_px"]),
            height_px=int(d["height_px"]),
            fx_px=float(d["fx_px"]),
            fy_px=float(d["fy_px"]),
            cx_px=float(d["cx_px"]),
            cy_px=float(d["cy_px"]),
        )


@dataclass(frozen=True, eq=False)
class Frame:
    """One capture. ``colour_bgr`` is HxWx3 uint8; ``depth`` is HxW uint16 aligned to the
    colour image in units of ``depth_unit_mm`` (0 = no depth) or None for colour-only sources.

    ``capture_s`` is the exposure mid-point on the monotonic clock of this process;
    ``seq`` is the source's frame counter, so a gap in ``seq`` is a dropped frame.
    """

    seq: int
    capture_s: float
    colour_bgr: NDArray[Any]
    depth: NDArray[Any] | None
    intrinsics: Intrinsics
    depth_unit_mm: float = 1.0
