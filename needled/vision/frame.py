"""Camera frames and intrinsics shared by every source, the renderer and the pipeline."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needled.vision.depthbias import DepthBias


@dataclass(frozen=True)
class Intrinsics:
    """Intrinsics of the colour image (pixels) and its lens distortion, OpenCV's
    (k1, k2, p1, p2, k3) model; all zero for an image whose distortion is already removed."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def distorted(self) -> bool:
        return any(c != 0.0 for c in self.distortion)

    def undistort_px(self, u_px: float, v_px: float) -> tuple[float, float]:
        """Where pixel (u, v) would be in a distortion-free image of the same fx, fy, cx, cy."""
        if not self.distorted:
            return u_px, v_px
        # One point: the same iteration as undistort_normalised in floats (a marker a frame
        # each: on one-element arrays numpy's call overhead was ~6 % of the daemon's CPU).
        k1, k2, p1, p2, k3 = self.distortion
        xd, yd = (u_px - self.cx_px) / self.fx_px, (v_px - self.cy_px) / self.fy_px
        x, y = xd, yd
        for _ in range(UNDISTORT_ITERATIONS):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            x, y = (xd - dx) / radial, (yd - dy) / radial
        return x * self.fx_px + self.cx_px, y * self.fy_px + self.cy_px

    def matrix(self) -> NDArray[np.float64]:
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]]
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "width_px": self.width_px,
            "height_px": self.height_px,
            "fx_px": self.fx_px,
            "fy_px": self.fy_px,
            "cx_px": self.cx_px,
            "cy_px": self.cy_px,
            "distortion": list(self.distortion),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Intrinsics:
        return cls(
            width_px=int(d["width_px"]),
            height_px=int(d["height_px"]),
            fx_px=float(d["fx_px"]),
            fy_px=float(d["fy_px"]),
            cx_px=float(d["cx_px"]),
            cy_px=float(d["cy_px"]),
            distortion=_five(d.get("distortion", (0.0,) * 5)),
        )


def _five(values: Any) -> tuple[float, float, float, float, float]:
    k = [float(v) for v in values]
    if len(k) != 5:
        raise ValueError("distortion needs five coefficients (k1, k2, p1, p2, k3)")
    return (k[0], k[1], k[2], k[3], k[4])


Distortion = tuple[float, float, float, float, float]


def distort_normalised(
    x: NDArray[np.float64], y: NDArray[np.float64], k: Distortion
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Ideal normalised image coordinates -> distorted ones (OpenCV's Brown-Conrady)."""
    k1, k2, p1, p2, k3 = k
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (
        x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
        y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
    )


UNDISTORT_ITERATIONS = 8


def undistort_normalised(
    xd: NDArray[np.float64],
    yd: NDArray[np.float64],
    k: Distortion,
    iterations: int = UNDISTORT_ITERATIONS,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Inverse of :func:`distort_normalised` by fixed-point iteration (as OpenCV's
    undistortPoints): converges to far below a micro-pixel for a lens of a few per cent."""
    k1, k2, p1, p2, k3 = k
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        x = (xd - dx) / radial
        y = (yd - dy) / radial
    return x, y


@dataclass(frozen=True, eq=False)
class Frame:
    """One capture. ``colour_bgr`` is HxWx3 uint8; ``depth`` is HxW uint16 aligned to the
    colour image in units of ``depth_unit_mm`` (0 = no depth) or None for colour-only sources.

    ``capture_s`` is the exposure mid-point on the monotonic clock of this process;
    ``seq`` is the source's frame counter, so a gap in ``seq`` is a dropped frame.
    ``depth_bias``: the depth unit's measured bias map (a camera calibration's), which the
    depth measurements correct for; None: depth taken as delivered.
    """

    seq: int
    capture_s: float
    colour_bgr: NDArray[Any]
    depth: NDArray[Any] | None
    intrinsics: Intrinsics
    depth_unit_mm: float = 1.0
    depth_bias: DepthBias | None = None
