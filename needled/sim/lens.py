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


class RayField:
    """The lens's rays at every pixel centre, undistorted once, and their gradients: a
    patch's sub-sample rays are then a linearisation inside each pixel (the field's
    curvature moves a ray by far under a micro-pixel), not a fresh undistortion per frame."""

    def __init__(self, lens: Lens, width_px: int, height_px: int) -> None:
        u = np.arange(width_px, dtype=np.float64)
        v = np.arange(height_px, dtype=np.float64)
        self._x, self._y = lens.rays(u[None, :], v[:, None])
        self._x_du = np.gradient(self._x, axis=1)
        self._x_dv = np.gradient(self._x, axis=0)
        self._y_du = np.gradient(self._y, axis=1)
        self._y_dv = np.gradient(self._y, axis=0)
        # The same field in float32 for the markers' per-frame sampling (11 MB at 720p).
        self._f32 = tuple(
            a.astype(np.float32)
            for a in (self._x, self._x_du, self._x_dv, self._y, self._y_du, self._y_dv)
        )

    @property
    def centres(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The rays (x, y) at every pixel centre (H x W each): ``lens.rays`` of the grid."""
        return self._x, self._y

    def pixel_subsamples(
        self, u0: int, u1: int, v0: int, v1: int, n: int
    ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Rays of n x n sub-samples per pixel of [v0, v1) x [u0, u1), float32, grouped
        by pixel: arrays of shape (v1 - v0, u1 - u0, n * n), so a pixel's coverage is a
        sum over the last (contiguous) axis."""
        off = ((np.arange(n) + 0.5) / n - 0.5).astype(np.float32)
        off_v = np.repeat(off, n)  # sub-sample k = (row k // n, column k % n)
        off_u = np.tile(off, n)
        x, x_du, x_dv, y, y_du, y_dv = self._f32
        out = []
        for f, d_u, d_v in ((x, x_du, x_dv), (y, y_du, y_dv)):
            sub = off_v * d_v[v0:v1, u0:u1, None]
            sub += f[v0:v1, u0:u1, None]
            sub += off_u * d_u[v0:v1, u0:u1, None]
            out.append(sub)
        return out[0], out[1]

    def subsamples(
        self, u0: int, u1: int, v0: int, v1: int, n: int
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Rays of n x n sub-samples per pixel of [v0, v1) x [u0, u1): arrays of
        (v1 - v0) * n rows by (u1 - u0) * n columns."""
        off = (np.arange(n) + 0.5) / n - 0.5
        out = []
        for f, d_u, d_v in ((self._x, self._x_du, self._x_dv), (self._y, self._y_du, self._y_dv)):
            c, a, b = f[v0:v1, u0:u1], d_u[v0:v1, u0:u1], d_v[v0:v1, u0:u1]
            sub = (
                c[:, None, :, None]
                + off[None, :, None, None] * b[:, None, :, None]
                + off[None, None, None, :] * a[:, None, :, None]
            )
            out.append(sub.reshape((v1 - v0) * n, (u1 - u0) * n))
        return out[0], out[1]
