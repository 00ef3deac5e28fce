"""Camera frames and intrinsics shared by every source, the renderer and the pipeline."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from needled.vision.depthbias import DepthBias

# The lens models a camera may report its distortion in, by librealsense's names (OpenCV's
# own is "brown_conrady"). Each maps an ideal normalised point to the distorted one; the
# coefficients are (k1, k2, p1, p2, k3), or (k1, k2, k3, k4, unused) for the fisheye model.
# - brown_conrady: OpenCV's: x f(r) + tangential(x, y), f(r) = 1 + k1 r^2 + k2 r^4 + k3 r^6.
# - inverse_brown_conrady: the tangential terms taken of the radially distorted point,
#   tangential(x f, y f) with r from (x, y); what a D400's colour stream reports. The SDK
#   (librealsense 2.59, measured) projects "modified_brown_conrady" with the same map.
# - kannala_brandt4: equidistant fisheye, theta (1 + k1 theta^2 + ... + k4 theta^8).
DISTORTION_MODELS = ("brown_conrady", "inverse_brown_conrady", "kannala_brandt4")


@dataclass(frozen=True)
class Intrinsics:
    """Intrinsics of the colour image (pixels) and its lens distortion: coefficients in one
    of DISTORTION_MODELS (OpenCV's Brown-Conrady unless the camera says otherwise); all zero
    for an image whose distortion is already removed."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    distortion_model: str = "brown_conrady"

    def __post_init__(self) -> None:
        if self.distortion_model not in DISTORTION_MODELS:
            raise ValueError(
                f"distortion model {self.distortion_model!r} is not one of {DISTORTION_MODELS}"
            )

    @property
    def distorted(self) -> bool:
        return any(c != 0.0 for c in self.distortion)

    def undistort_px(self, u_px: float, v_px: float) -> tuple[float, float]:
        """Where pixel (u, v) would be in a distortion-free image of the same fx, fy, cx, cy."""
        if not self.distorted:
            return u_px, v_px
        # In floats (undistort_normalised takes either): a marker a frame each, and on
        # one-element arrays numpy's call overhead was ~6 % of the daemon's CPU.
        x, y = undistort_normalised(
            (u_px - self.cx_px) / self.fx_px,
            (v_px - self.cy_px) / self.fy_px,
            self.distortion,
            model=self.distortion_model,
        )
        return float(x) * self.fx_px + self.cx_px, float(y) * self.fy_px + self.cy_px

    def project_px(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """Camera-frame points (N x 3, any unit, z > 0) -> their pixels (N x 2), the lens's
        distortion applied."""
        xd, yd = distort_normalised(
            points[:, 0] / points[:, 2],
            points[:, 1] / points[:, 2],
            self.distortion,
            model=self.distortion_model,
        )
        return np.stack([xd * self.fx_px + self.cx_px, yd * self.fy_px + self.cy_px], axis=1)

    def rays(
        self, u_px: NDArray[np.float64], v_px: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Pixels -> the ray (x, y, 1) each one sees (the lens's distortion removed)."""
        return undistort_normalised(
            (u_px - self.cx_px) / self.fx_px,
            (v_px - self.cy_px) / self.fy_px,
            self.distortion,
            model=self.distortion_model,
        )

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
            "distortion_model": self.distortion_model,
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
            distortion_model=str(d.get("distortion_model", "brown_conrady")),
        )


def _five(values: Any) -> tuple[float, float, float, float, float]:
    k = [float(v) for v in values]
    if len(k) != 5:
        raise ValueError("distortion needs five coefficients (k1, k2, p1, p2, k3)")
    return (k[0], k[1], k[2], k[3], k[4])


Distortion = tuple[float, float, float, float, float]


# Floats or arrays: every function below is arithmetic (and numpy's ufuncs) only.
Coordinate = TypeVar("Coordinate", float, NDArray[np.float64])


def distort_normalised(
    x: Coordinate, y: Coordinate, k: Distortion, model: str = "brown_conrady"
) -> tuple[Coordinate, Coordinate]:
    """Ideal normalised image coordinates -> distorted ones, in ``model``."""
    if model == "kannala_brandt4":
        scale = _fisheye_scale(x, y, k)
        return x * scale, y * scale
    k1, k2, p1, p2, k3 = k
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    if model == "inverse_brown_conrady":
        xs, ys = x * radial, y * radial
        return xs + _tangential(xs, ys, r2, p1, p2), ys + _tangential(ys, xs, r2, p2, p1)
    return x * radial + _tangential(x, y, r2, p1, p2), y * radial + _tangential(y, x, r2, p2, p1)


def _tangential(a: Coordinate, b: Coordinate, r2: Coordinate, p: float, q: float) -> Coordinate:
    """Brown-Conrady's tangential shift along the coordinate ``a`` (``b`` the other one):
    2 p a b + q (r^2 + 2 a^2); x takes (p1, p2), y takes (p2, p1)."""
    return 2.0 * p * a * b + q * (r2 + 2.0 * a * a)


def _fisheye_scale(x: Coordinate, y: Coordinate, k: Distortion) -> Any:
    """Kannala-Brandt: distorted radius / ideal radius at (x, y)."""
    r = np.hypot(x, y)
    theta = np.arctan(r)
    t2 = theta * theta
    theta_d = theta * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
    return np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)


UNDISTORT_ITERATIONS = 8


def undistort_normalised(
    xd: Coordinate,
    yd: Coordinate,
    k: Distortion,
    iterations: int = UNDISTORT_ITERATIONS,
    model: str = "brown_conrady",
) -> tuple[Coordinate, Coordinate]:
    """Inverse of :func:`distort_normalised` by fixed-point iteration (as OpenCV's
    undistortPoints; the fisheye's radius by Newton's method): converges to far below a
    micro-pixel for a lens of a few per cent."""
    if model == "kannala_brandt4":
        return _fisheye_undistort(xd, yd, k, iterations)
    k1, k2, p1, p2, k3 = k
    x, y = xd, yd
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        # Brown: d = x radial + t(x); inverse Brown: d = xs + t(xs), xs = x radial.
        tx, ty = (x * radial, y * radial) if model == "inverse_brown_conrady" else (x, y)
        x = (xd - _tangential(tx, ty, r2, p1, p2)) / radial
        y = (yd - _tangential(ty, tx, r2, p2, p1)) / radial
    return x, y


def _fisheye_undistort(
    xd: Coordinate, yd: Coordinate, k: Distortion, iterations: int
) -> tuple[Any, Any]:
    # theta_d(theta) = theta (1 + k1 theta^2 + ...) is monotonic over a real lens's field:
    # Newton's method from theta = theta_d, then the ray's radius is tan(theta).
    rd = np.hypot(xd, yd)
    theta = rd
    for _ in range(iterations):
        t2 = theta * theta
        f = theta * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))) - rd
        df = 1.0 + t2 * (3.0 * k[0] + t2 * (5.0 * k[1] + t2 * (7.0 * k[2] + t2 * 9.0 * k[3])))
        theta = theta - f / df
    scale = np.where(rd > 1e-12, np.tan(theta) / np.maximum(rd, 1e-12), 1.0)
    return xd * scale, yd * scale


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
