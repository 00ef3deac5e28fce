"""The depth unit's fixed spatial bias, as an inverse-depth offset map.

A stereo depth unit measures disparity; a disparity error that depends on where in the
image the pixel is (the unit's rectification, its projector pattern) is an offset in
inverse depth, the same at every distance: ``1 / d = a / z + e(u, v)`` for a true depth
``z``, a reported one ``d``, a scale ``a`` (the baseline's error) and the offset ``e``. In
millimetres that is a bias growing as ``z^2``, so one measured at the camera-calibration
board's distance serves at the robot's.

The map is a coarse grid (``cell_px``) interpolated bilinearly: the bias varies over a
hundred pixels or more, a marker's depth patch spans a few tens. It is fitted, with the
scale, from the board's views (:func:`fit_depth_model`); vision corrects each marker's
depth with it (:meth:`DepthBias.correct_mm`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

# Grid spacing (px): a third of the shortest bias correlation worth correcting (~120 px).
CELL_PX = 40
# Smoothness of the map against its data: the weight of a cell's curvature (second
# difference to its neighbours) relative to the samples in a cell (1: a synthetic field of
# ~150 px features corrected to 0.013 mm at 450 mm; 10: 0.08 mm, over-smoothed).
SMOOTHNESS = 1.0
# Each node's pull to no bias, relative to the curvature's weight: where the board never
# was, the map goes to zero (at 1e-3 it followed the nearest slope out, past 2 mm at 450 mm
# in an image corner).
ZERO_PULL = 0.1


class DepthBiasError(ValueError):
    """A depth bias map that cannot be used, with the reason."""


@dataclass(frozen=True)
class DepthBias:
    """``offset_per_mm[row, col]``: the inverse-depth offset (1/mm) at grid node
    (col * cell_px, row * cell_px), reported depth already scaled by the calibration's
    depth scale. The true depth is ``d / (1 - e * d)``."""

    cell_px: int
    width_px: int
    height_px: int
    offset_per_mm: NDArray[np.float64]

    def at(self, u_px: float, v_px: float) -> float:
        """The inverse-depth offset at a pixel (1/mm), bilinear between grid nodes."""
        g = self.offset_per_mm
        x = min(max(u_px / self.cell_px, 0.0), g.shape[1] - 1.0)
        y = min(max(v_px / self.cell_px, 0.0), g.shape[0] - 1.0)
        c0, r0 = min(int(x), g.shape[1] - 2), min(int(y), g.shape[0] - 2)
        fx, fy = x - c0, y - r0
        top = g[r0, c0] * (1 - fx) + g[r0, c0 + 1] * fx
        bottom = g[r0 + 1, c0] * (1 - fx) + g[r0 + 1, c0 + 1] * fx
        return float(top * (1 - fy) + bottom * fy)

    def at_px(self, u_px: NDArray[Any], v_px: NDArray[Any]) -> NDArray[np.float64]:
        """:meth:`at` of many pixels at once (arrays of one shape)."""
        g = self.offset_per_mm
        x = np.clip(np.asarray(u_px, dtype=np.float64) / self.cell_px, 0.0, g.shape[1] - 1.0)
        y = np.clip(np.asarray(v_px, dtype=np.float64) / self.cell_px, 0.0, g.shape[0] - 1.0)
        c0 = np.minimum(x.astype(int), g.shape[1] - 2)
        r0 = np.minimum(y.astype(int), g.shape[0] - 2)
        fx, fy = x - c0, y - r0
        top = g[r0, c0] * (1 - fx) + g[r0, c0 + 1] * fx
        bottom = g[r0 + 1, c0] * (1 - fx) + g[r0 + 1, c0 + 1] * fx
        return np.asarray(top * (1 - fy) + bottom * fy)

    def correct_mm(self, depth_mm: float, u_px: float, v_px: float) -> float:
        """The true depth (mm) of a reported (scaled) depth at a pixel."""
        return depth_mm / (1.0 - self.at(u_px, v_px) * depth_mm)

    def bias_mm(self, depth_mm: float, u_px: float, v_px: float) -> float:
        """How far the reported depth is from the true one at this depth and pixel (mm)."""
        return depth_mm - self.correct_mm(depth_mm, u_px, v_px)

    def to_dict(self) -> dict[str, Any]:
        return {
            "cell_px": self.cell_px,
            "width_px": self.width_px,
            "height_px": self.height_px,
            "offset_per_mm": [[float(v) for v in row] for row in self.offset_per_mm],
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DepthBias:
        try:
            cell, w, h = int(data["cell_px"]), int(data["width_px"]), int(data["height_px"])
            grid = np.asarray(data["offset_per_mm"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise DepthBiasError(f"depth bias map malformed: {exc!r}") from None
        shape = _grid_shape(w, h, cell) if cell > 0 and w > 0 and h > 0 else None
        if shape is None or grid.shape != shape:
            raise DepthBiasError(
                f"depth bias map of {grid.shape} nodes does not fit {w} x {h} px in {cell} px"
            )
        # 1e-5 /mm is 2 mm at 450 mm: far beyond a working unit's bias.
        if not np.all(np.isfinite(grid)) or float(np.abs(grid).max()) > 1e-5:
            raise DepthBiasError("depth bias map values must be finite and below 1e-5 /mm")
        return cls(cell, w, h, grid)


def _grid_shape(width_px: int, height_px: int, cell_px: int) -> tuple[int, int]:
    return (math.ceil((height_px - 1) / cell_px) + 1, math.ceil((width_px - 1) / cell_px) + 1)


def fit_depth_model(
    samples: list[tuple[NDArray[Any], NDArray[Any], NDArray[Any], NDArray[Any]]],
    width_px: int,
    height_px: int,
    cell_px: int = CELL_PX,
) -> tuple[float, DepthBias, float]:
    """The depth unit's scale and bias map from samples ``(u_px, v_px, reported_mm,
    true_mm)`` (one tuple per board view; true depth from the board's fitted pose).

    Solves ``1 / d = p / z + e(u, v)`` by least squares (``p`` the inverse of the scale,
    ``e`` on the grid, bilinear, with a curvature penalty that carries it over cells the
    board did not cover and a weak pull of every node to zero). Needs views at more than
    one distance: at one, ``p`` and the mean of ``e`` are the same thing. Returns (depth
    scale, map with the scale applied, residual RMS in mm at the samples' depths)."""
    # Imported here: the bias map's evaluation (every process with a camera) needs no scipy,
    # whose import is a large part of a process's start; only this fit does.
    from scipy.sparse import coo_matrix, vstack

    rows, cols = _grid_shape(width_px, height_px, cell_px)
    n_nodes = rows * cols
    blocks, rhs, depths = [], [], []
    for u, v, d_mm, z_mm in samples:
        x = np.clip(u / cell_px, 0.0, cols - 1.0)
        y = np.clip(v / cell_px, 0.0, rows - 1.0)
        c0 = np.minimum(x.astype(int), cols - 2)
        r0 = np.minimum(y.astype(int), rows - 2)
        fx, fy = x - c0, y - r0
        k = np.arange(u.size)
        entries = [
            (r0 * cols + c0, (1 - fx) * (1 - fy)),
            (r0 * cols + c0 + 1, fx * (1 - fy)),
            ((r0 + 1) * cols + c0, (1 - fx) * fy),
            ((r0 + 1) * cols + c0 + 1, fx * fy),
        ]
        # Rows scaled by z^2: each equation then weighs its error in millimetres.
        w = z_mm * z_mm
        r_idx = np.concatenate([k] * 5)
        c_idx = np.concatenate([e[0] + 1 for e in entries] + [np.zeros(u.size, dtype=int)])
        vals = np.concatenate([e[1] * w for e in entries] + [w / z_mm])
        blocks.append(coo_matrix((vals, (r_idx, c_idx)), shape=(u.size, n_nodes + 1)))
        rhs.append(w / d_mm)
        depths.append(z_mm)
    data = vstack(blocks).tocsr()
    n_rows = data.shape[0]
    # Curvature along rows and columns, scaled to the data's millimetres at a typical depth.
    z_typ = float(np.median(np.concatenate(depths)))
    lam = SMOOTHNESS * math.sqrt(n_rows / n_nodes) * z_typ * z_typ
    reg_r, reg_c, reg_v = [], [], []
    eq = 0
    for r in range(rows):
        for c in range(cols):
            for dr, dc in ((0, 1), (1, 0)):
                if r - dr >= 0 and r + dr < rows and c - dc >= 0 and c + dc < cols:
                    for node, val in (
                        ((r - dr) * cols + (c - dc), 1.0),
                        (r * cols + c, -2.0),
                        ((r + dr) * cols + (c + dc), 1.0),
                    ):
                        reg_r.append(eq)
                        reg_c.append(node + 1)
                        reg_v.append(lam * val)
                    eq += 1
    for node in range(n_nodes):  # nodes far from any sample go to no bias, not off a slope
        reg_r.append(eq)
        reg_c.append(node + 1)
        reg_v.append(lam * ZERO_PULL)
        eq += 1
    reg = coo_matrix((reg_v, (reg_r, reg_c)), shape=(eq, n_nodes + 1)).tocsr()
    a = vstack([data, reg]).tocsr()
    b = np.concatenate([*rhs, np.zeros(eq)])
    # Normal equations, dense: n_nodes + 1 unknowns (a few hundred), solved exactly.
    normal = (a.T @ a).toarray()
    sol = np.linalg.solve(normal, a.T @ b)
    p = float(sol[0])
    if not (math.isfinite(p) and p > 0):
        raise DepthBiasError(f"depth scale fit failed (p = {p})")
    # Each data row is z^2 / d - p z - e z^2: its error in mm (z^2 / d^2 ~ 1).
    residual_mm = data @ sol - np.concatenate(rhs)
    rms_mm = float(np.sqrt(np.mean(residual_mm**2)))
    scale = p  # z = p * d when e = 0
    # With reported depth scaled (d' = p * d): 1/d' = 1/z + e / p.
    grid = (sol[1:] / p).reshape(rows, cols)
    return scale, DepthBias(cell_px, width_px, height_px, grid), rms_mm
