"""The simulated camera's optics: where it sits and looks, and the correlated noise fields
its sensor and depth unit are drawn from."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from needled.sim.settings import SimCameraConfig


def camera_pose(cfg: SimCameraConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(R_robot_camera, t_robot_camera in m): camera looking down, then tilted."""

    def rot(axis: int, deg: float) -> NDArray[np.float64]:
        a = math.radians(deg)
        c, s = math.cos(a), math.sin(a)
        i, j = [(1, 2), (0, 2), (0, 1)][axis]
        r = np.eye(3)
        r[i, i], r[j, j] = c, c
        r[i, j], r[j, i] = (-s, s) if axis != 1 else (s, -s)
        return r

    down = np.diag([1.0, -1.0, -1.0])
    R = down @ rot(0, cfg.tilt_x_deg) @ rot(1, cfg.tilt_y_deg) @ rot(2, cfg.yaw_deg)
    return R, np.asarray(cfg.position_mm, dtype=float) / 1000.0


def smooth_field(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> NDArray:
    """Unit-variance Gaussian noise with a Gaussian correlation of ``sigma_px``."""
    f: NDArray[Any] = rng.standard_normal(shape, np.float32)
    if sigma_px > 0:
        f = cv2.GaussianBlur(f, (0, 0), sigma_px)
        f = f / max(float(f.std()), 1e-9)
    return f


NOISE_BANK = 4
NOISE_PAD = 64


class SensorNoise:
    """Pre-drawn banks of colour noise and correlated depth noise (drawn once: a frame takes
    a random window of one), and the D435's depth error model applied per frame."""

    def __init__(self, cfg: SimCameraConfig, rng: np.random.Generator, h: int, w: int) -> None:
        self.cfg = cfg
        self._rng = rng
        # Drawn and rounded in float32 (the banks are 12.6 M values at 720p: in float64 this
        # was ~1 s of every camera's start, the simulator's whole start being ~4 s).
        bank = rng.standard_normal((NOISE_BANK, h + NOISE_PAD, w + NOISE_PAD, 3), np.float32)
        bank *= np.float32(cfg.pixel_noise_8bit)
        np.rint(bank, out=bank)
        self._noise_pos = np.clip(bank, 0, 255).astype(np.uint8)
        np.negative(bank, out=bank)
        self._noise_neg = np.clip(bank, 0, 255).astype(np.uint8)
        self._depth_fields = np.stack(
            [
                smooth_field(rng, (h + NOISE_PAD, w + NOISE_PAD), cfg.depth_correlation_px)
                for _ in range(NOISE_BANK)
            ]
        )
        # Intel: RMS (mm) = z^2 * subpixel / (f * baseline), z in mm.
        self._depth_k = cfg.depth_subpixel / (cfg.depth_fx_px * cfg.depth_baseline_mm)
        self._bias_src: NDArray[Any] | None = None
        self._bias_scaled: NDArray[Any] | None = None

    def add_pixel_noise(self, colour: NDArray[Any]) -> None:
        if self.cfg.pixel_noise_8bit <= 0:
            return
        h, w = colour.shape[:2]
        k = int(self._rng.integers(NOISE_BANK))
        oy, ox = (int(v) for v in self._rng.integers(0, NOISE_PAD, 2))
        cv2.add(colour, self._noise_pos[k, oy : oy + h, ox : ox + w], dst=colour)
        cv2.subtract(colour, self._noise_neg[k, oy : oy + h, ox : ox + w], dst=colour)

    def depth(
        self, depth_mm: NDArray[Any], bias_per_mm2: NDArray[Any] | None = None
    ) -> NDArray[Any]:
        """Counts of the depth unit: Intel's error (z^2-scaled correlated noise), the fixed
        spatial bias ``bias_per_mm2 * z^2`` of this unit if given, its scale error."""
        cfg = self.cfg
        h, w = depth_mm.shape
        k = int(self._rng.integers(NOISE_BANK))
        oy, ox = (int(v) for v in self._rng.integers(0, NOISE_PAD, 2))
        field = self._depth_fields[k, oy : oy + h, ox : ox + w]
        # counts = (z + z^2 * (k * noise + bias)) * scale, as z * (z * e * k * scale + scale)
        # with e = noise + bias / k: five passes over the frame where the plain formula
        # takes eight (a whole-frame pass is ~0.3 ms, and the camera makes 30 a second).
        scale = np.float32((1.0 + cfg.depth_scale_error_frac) / cfg.depth_unit_mm)
        if self._depth_k > 0:
            e = field + self._bias_in_noise(bias_per_mm2) if bias_per_mm2 is not None else field
            gain = np.float32(self._depth_k) * scale
        elif bias_per_mm2 is not None:
            e, gain = bias_per_mm2, scale
        else:
            return self._counts(depth_mm * scale, h, w)
        noisy = e * depth_mm
        noisy *= gain
        noisy += scale
        noisy *= depth_mm
        return self._counts(noisy, h, w)

    def _bias_in_noise(self, bias_per_mm2: NDArray[Any]) -> NDArray[Any]:
        """``bias_per_mm2`` in units of the noise field (bias / k), computed once per field."""
        scaled = self._bias_scaled
        if self._bias_src is not bias_per_mm2 or scaled is None:
            scaled = (bias_per_mm2 * np.float32(1.0 / self._depth_k)).astype(np.float32)
            self._bias_src, self._bias_scaled = bias_per_mm2, scaled
        return scaled

    def _counts(self, noisy: NDArray[Any], h: int, w: int) -> NDArray[Any]:
        """Depth (in counts of depth_unit_mm, scale error applied) -> the unit's uint16."""
        np.clip(noisy, 0, 65535, out=noisy)
        np.rint(noisy, out=noisy)
        out = noisy.astype(np.uint16)
        n_bad = int(self.cfg.depth_invalid_frac * h * w)
        if n_bad:
            idx = self._rng.integers(0, h * w, n_bad)
            out.reshape(-1)[idx] = 0
        return out


# OpenCV's anti-aliased polygon fill covers ~0.7 px past each edge (measured: a 79.7 px wide
# rectangle fills 81.1 px of coverage): every face drawn 1.4 px too large, which an edge
# read to a tenth of a pixel (the base plate's outline) sees as the plate 0.3 mm larger at
# 0.45 m. Faces are drawn inset by it, so each edge's coverage ramp is centred on it.
AA_FATTEN_PX = 0.7


def inset_px(uv: NDArray[np.float64], by_px: float) -> NDArray[np.float64]:
    """Convex polygon ``uv`` (K x 2 pixels, either turn) with each edge moved ``by_px``
    inwards; unchanged where it is too small for that (under ~4 px across)."""
    k = len(uv)
    if k < 3:
        return uv
    edge = np.roll(uv, -1, axis=0) - uv
    length = np.linalg.norm(edge, axis=1)
    if np.any(length < 1e-6):
        return uv
    centre = uv.mean(axis=0)
    # Each edge's normal towards the centre (a convex polygon's centre is inside it).
    normal = np.stack([-edge[:, 1], edge[:, 0]], axis=1) / length[:, None]
    depth = np.einsum("ij,ij->i", centre - uv, normal)
    if np.min(np.abs(depth)) < 2.0 * by_px + 2.0:
        return uv
    inward = normal * np.sign(depth)[:, None]
    # Vertex i is where edges i-1 and i, each moved inwards, meet (all at once: a frame
    # draws hundreds of faces).
    a0 = np.roll(uv + by_px * inward, 1, axis=0)  # a point of edge i-1, moved
    da = np.roll(edge, 1, axis=0)
    b0 = uv + by_px * inward
    det = da[:, 0] * edge[:, 1] - da[:, 1] * edge[:, 0]
    gap = b0 - a0
    in_line = np.abs(det) < 1e-9 * np.roll(length, 1) * length  # edges in line: move it
    s = (gap[:, 0] * edge[:, 1] - gap[:, 1] * edge[:, 0]) / np.where(in_line, 1.0, det)
    return np.where(in_line[:, None], b0, a0 + s[:, None] * da)


# The longest stretch of a face's edge drawn straight in the image (m; ~10 px at 0.45 m).
# 20 mm stretches left the base plate's outline 0.6 mrad turned at a 14-degree camera tilt.
EDGE_POINT_M = 0.005


def along_edges(corners: NDArray[np.float64], step_m: float) -> NDArray[np.float64]:
    """A polygon's corners (K x 3) with points added along each edge, at most ``step_m``
    apart, in order."""
    edge = np.roll(corners, -1, axis=0) - corners
    n = np.maximum(1, np.ceil(np.linalg.norm(edge, axis=1) / step_m).astype(int))
    which = np.repeat(np.arange(len(corners)), n)
    frac = np.arange(len(which)) - np.repeat(np.cumsum(n) - n, n)
    return np.asarray(corners[which] + edge[which] * (frac / n[which])[:, None])
