"""The simulated camera's TRUE optics: focal lengths, principal point and lens distortion as
built, which differ from what the camera reports in its frame header (the factory values a
RealSense reports). The renderer projects and casts rays with these; nothing else sees them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from needled.vision.frame import Distortion, Intrinsics, distort_normalised, undistort_normalised


@dataclass(frozen=True)
class Lens:
    """Pinhole + Brown-Conrady lens (pixels; OpenCV's k1, k2, p1, p2, k3)."""

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    distortion: Distortion = (0.0, 0.0, 0.0, 0.0, 0.0)

    @classmethod
    def of(cls, intr: Intrinsics) -> Lens:
        """The lens exactly as ``intr`` describes it (a camera that reports the truth)."""
        return cls(intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px, intr.distortion)

    def project(self, pc: NDArray[np.float64]) -> NDArray[np.float64]:
        """Camera-frame points (N x 3, z > 0) -> distorted pixels (N x 2)."""
        z = pc[:, 2]
        xd, yd = distort_normalised(pc[:, 0] / z, pc[:, 1] / z, self.distortion)
        return np.stack([self.fx_px * xd + self.cx_px, self.fy_px * yd + self.cy_px], axis=1)

    def rays(
        self, u_px: NDArray[np.float64], v_px: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Pixels (broadcast together) -> the normalised ray (x, y, 1) each one sees."""
        xd = np.broadcast_to((u_px - self.cx_px) / self.fx_px, np.broadcast(u_px, v_px).shape)
        yd = np.broadcast_to((v_px - self.cy_px) / self.fy_px, xd.shape)
        if not any(self.distortion):
            return np.array(xd, dtype=np.float64), np.array(yd, dtype=np.float64)
        return undistort_normalised(
            np.array(xd, np.float64), np.array(yd, np.float64), self.distortion
        )

    def to_dict(self) -> dict[str, object]:
        return {
            "fx_px": self.fx_px,
            "fy_px": self.fy_px,
            "cx_px": self.cx_px,
            "cy_px": self.cy_px,
            "distortion": list(self.distortion),
        }
