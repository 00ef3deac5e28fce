"""A ChArUco board held in front of the simulated camera (camera calibration): rendered
through the camera's TRUE lens on top of the scene, with its depth, lit like the drape.

The board is a printed sheet on a stiff plate with a white border; its print may be scaled
slightly (a printer's error), which is the calibration's length reference error."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needled.sim.lens import Lens, RayField
from needled.sim.settings import SimBuildConfig
from needled.vision.charuco import BoardPose, BoardSpec

PX_PER_MM = 10.0  # the print's resolution in the simulator: far finer than a camera pixel
BORDER_M = 0.012  # white plate beyond the printed squares
SUPERSAMPLE = 4  # 16 coverage levels a pixel: ChArUco corners land to ~0.08 px (a real sensor)
PAPER_ALBEDO = 0.92
ROWS_PER_BLOCK = 48


class HeldBoard:
    """A board at ``pose`` (camera frame); ``print_scale`` = printed size / nominal."""

    def __init__(self, spec: BoardSpec, pose: BoardPose, print_scale: float = 1.0) -> None:
        self.spec = spec
        self.pose = pose
        self.scale = print_scale
        self._tex = spec.image(PX_PER_MM).astype(np.float32) / 255.0
        self._R = pose.rotation()
        self._c = np.asarray(pose.centre_m, dtype=np.float64)
        # The board does not move while held: its patch is computed once, then composited.
        self._patch: tuple[int, int, NDArray[Any], NDArray[Any], NDArray[Any]] | None = None

    def _outline_cam(self) -> NDArray[np.float64]:
        w = self.spec.width_m * self.scale / 2 + BORDER_M
        h = self.spec.height_m * self.scale / 2 + BORDER_M
        local = np.array([[-w, -h, 0.0], [w, -h, 0.0], [w, h, 0.0], [-w, h, 0.0]])
        return np.asarray(self._c + local @ self._R.T, dtype=np.float64)

    def render_into(
        self,
        colour: NDArray[Any],
        depth_mm: NDArray[Any],
        lens: Lens,
        rays: RayField,
        illum: NDArray[Any],
    ) -> None:
        if self._patch is None:
            self.prepare(lens, rays, depth_mm.shape)
        assert self._patch is not None
        u0, v0, cover, grey, z_mm = self._patch
        if cover.size == 0:
            return
        v1, u1 = v0 + cover.shape[0], u0 + cover.shape[1]
        lit = grey * 255.0 * PAPER_ALBEDO * illum[v0:v1, u0:u1]
        patch = colour[v0:v1, u0:u1].astype(np.float32)
        out = patch * (1.0 - cover[..., None]) + lit[..., None]
        colour[v0:v1, u0:u1] = np.clip(out, 0, 255).astype(np.uint8)
        dpatch = depth_mm[v0:v1, u0:u1]
        solid = cover > 0.5
        dpatch[solid] = z_mm[solid]

    def prepare(self, lens: Lens, rays: RayField, shape: tuple[int, ...]) -> None:
        """Compute the board's image once (a second or two: do it before handing the board
        to a renderer, so the camera never stalls on it). ``rays``: the renderer's own
        sub-sample ray field of ``lens``."""
        self._patch = self._compute(lens, rays, shape)

    def _compute(
        self, lens: Lens, rays: RayField, shape: tuple[int, ...]
    ) -> tuple[int, int, NDArray[Any], NDArray[Any], NDArray[Any]]:
        """(u0, v0, coverage, grey level 0-1, depth mm) of the board's image patch."""
        empty = np.zeros((0, 0))
        h_img, w_img = shape[0], shape[1]
        corners = self._outline_cam()
        if (corners[:, 2] <= 0.05).any():
            return 0, 0, empty, empty, empty
        uv = lens.project(corners)
        u0, v0 = (max(int(np.floor(v)) - 2, 0) for v in uv.min(axis=0))
        u1 = min(int(np.ceil(uv[:, 0].max())) + 3, w_img)
        v1 = min(int(np.ceil(uv[:, 1].max())) + 3, h_img)
        if u1 <= u0 or v1 <= v0:
            return 0, 0, empty, empty, empty
        cover = np.zeros((v1 - v0, u1 - u0), np.float32)
        grey = np.zeros_like(cover)
        z_mm = np.zeros_like(cover)
        # Blocks of rows keep the sub-sample arrays to a few tens of MB.
        for r0 in range(v0, v1, ROWS_PER_BLOCK):
            r1 = min(r0 + ROWS_PER_BLOCK, v1)
            c, g, z = self._rows(rays, u0, u1, r0, r1)
            cover[r0 - v0 : r1 - v0], grey[r0 - v0 : r1 - v0], z_mm[r0 - v0 : r1 - v0] = c, g, z
        return u0, v0, cover, grey, z_mm

    def _rows(
        self, rays: RayField, u0: int, u1: int, v0: int, v1: int
    ) -> tuple[NDArray[Any], NDArray[Any], NDArray[Any]]:
        n = SUPERSAMPLE
        xs, ys = rays.subsamples(u0, u1, v0, v1, n)
        nrm = self._R[:, 2]
        t = float(nrm @ self._c) / (nrm[0] * xs + nrm[1] * ys + nrm[2])
        # Board-local coordinates of each sub-sample (m from the board centre).
        px, py, pz = t * xs - self._c[0], t * ys - self._c[1], t - self._c[2]
        a = px * self._R[0, 0] + py * self._R[1, 0] + pz * self._R[2, 0]
        b = px * self._R[0, 1] + py * self._R[1, 1] + pz * self._R[2, 1]
        half_w = self.spec.width_m * self.scale / 2
        half_h = self.spec.height_m * self.scale / 2
        on_plate = (np.abs(a) <= half_w + BORDER_M) & (np.abs(b) <= half_h + BORDER_M) & (t > 0)
        th, tw = self._tex.shape
        col = ((a + half_w) / (2 * half_w) * tw).astype(np.int64)
        row = ((b + half_h) / (2 * half_h) * th).astype(np.int64)
        printed = (col >= 0) & (col < tw) & (row >= 0) & (row < th)
        value = np.ones_like(a)
        value[printed] = self._tex[row[printed], col[printed]]
        shape = (v1 - v0, n, u1 - u0, n)
        cover = on_plate.reshape(shape).mean(axis=(1, 3))
        grey = (value * on_plate).reshape(shape).mean(axis=(1, 3))
        z_mm = (t * 1000.0).reshape(shape).mean(axis=(1, 3))
        return cover, grey, z_mm


@dataclass(frozen=True)
class BoardPlacement:
    """Which board, held where, printed at what scale: what the camera builds its
    :class:`HeldBoard` from (small enough to hand to the camera's process)."""

    spec: BoardSpec
    pose: BoardPose
    print_scale: float


def held_where_asked(
    req: dict[str, Any], hand: SimBuildConfig, print_scale: float, rng: np.random.Generator
) -> BoardPlacement:
    """The board a person holds where ``req["pose"]`` asks (``req["spec"]``: which board),
    off by a hand's unsteadiness (ValueError, KeyError, TypeError: a malformed request)."""
    asked = BoardPose.from_dict(req["pose"])
    spec = BoardSpec(**req["spec"]) if "spec" in req else BoardSpec()
    sigma_m = hand.hand_position_mm / 1000.0
    x, y, z = (float(c + rng.normal(0.0, sigma_m)) for c in asked.centre_m)
    held = BoardPose(
        (x, y, z),
        asked.tilt_x_deg + float(rng.normal(0.0, hand.hand_angle_deg)),
        asked.tilt_y_deg + float(rng.normal(0.0, hand.hand_angle_deg)),
        asked.roll_deg + float(rng.normal(0.0, hand.hand_angle_deg)),
    )
    return BoardPlacement(spec, held, print_scale)
