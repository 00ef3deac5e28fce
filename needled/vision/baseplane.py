"""The robot base's top face in the depth image: its plane, and so the base's tilt.

The base carries one marker (Ref_0). Its place fixes where the base is, not how it is
tilted: identification holds that tilt only by the marker's placement prior, and a tilt
the fit gets wrong tips every target the robot is given in its own frame by the tilt times
the target's distance (8 mrad at 150 mm is 1.2 mm). The base plate is flat and ~0.26 m
across: the depth pixels on it give its plane to a fraction of a milliradian.

Where the plate is comes from a prediction (the URDF's faces placed by a rough camera
pose, e.g. identification's first guess): only pixels well inside the predicted faces and
near the predicted plane are used (cables, a glove, the platform's bars above the plate
and the skin around it are not the plate), then a least-squares plane with one outlier
pass.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from needled.vision.depthbias import DepthBias
from needled.vision.frame import Intrinsics

# The fewest plate pixels a plane is taken from (a fifth of one side bar's at 0.45 m).
MIN_PIXELS = 2000
# The least share of the depth pixels inside the predicted faces that must lie on the plane
# found: the platform's bars and posts above the plate, a cable across it, take some; a
# plate mostly elsewhere than predicted is not read.
MIN_ON_PLANE_FRAC = 0.5
# How far off the optical axis (tan of the angle) a face corner may be projected: ~56 deg,
# past a D435's colour field (~35 deg half-width).
MAX_FIELD = 1.5


@dataclass(frozen=True)
class DepthView:
    """One depth image and what reads it: units, intrinsics (with the lens), bias map; and
    the colour image (BGR) it is aligned to, where it came with one."""

    depth: NDArray[np.uint16]
    intrinsics: Intrinsics
    depth_unit_mm: float
    depth_bias: DepthBias | None = None
    colour: NDArray[np.uint8] | None = None

    def z_mm(self, u_px: NDArray[np.intp], v_px: NDArray[np.intp]) -> NDArray[np.float64]:
        """The depth (mm, the unit's bias removed) at pixels (u, v); NaN where none."""
        raw = self.depth[v_px, u_px]
        z = np.where(raw > 0, raw * float(self.depth_unit_mm), np.nan)
        if self.depth_bias is not None:
            z = z / (1.0 - self.depth_bias.at_px(u_px, v_px) * z)
        return np.asarray(z, dtype=np.float64)


@dataclass(frozen=True)
class PlaneSeen:
    """The plane the pixels gave: unit normal (camera frame, towards the camera),
    offset (``normal . p = offset_mm``), RMS of the pixels about it, how many, and the
    normal's 1-sigma from their scatter alone (rad; the bias a depth unit keeps is not in
    it)."""

    normal: NDArray[np.float64]
    offset_mm: float
    rms_mm: float
    pixels: int
    sigma_rad: float


class PlaneNotSeen(ValueError):
    """No plane could be read, with the reason."""


def plate_plane(
    views: Sequence[DepthView],
    faces_mm: Sequence[NDArray[np.float64]],
    gate_mm: float,
) -> PlaneSeen:
    """The plane of the faces ``faces_mm`` (convex polygons, camera frame, mm, all on one
    predicted plane) from the pixels of ``views`` inside them and within ``gate_mm`` of
    the predicted plane."""
    pred_n, pred_d = _plane_of(np.concatenate(list(faces_mm)))
    pts = np.concatenate([_points_inside(v, faces_mm) for v in views])
    if len(pts) == 0:
        raise PlaneNotSeen("no depth pixel inside the base plate's predicted faces")
    inside = len(pts)
    near = np.abs(pts @ pred_n - pred_d) <= gate_mm
    pts = pts[near]
    for _ in range(2):  # fit, then drop what is past 3 RMS (something lying on the plate)
        if len(pts) < MIN_PIXELS:
            raise PlaneNotSeen(
                f"{len(pts)} depth pixels on the base plate, at least {MIN_PIXELS} needed"
            )
        n, d = _plane_of(pts)
        dist, rms = _off_plane(pts, n, d)
        pts = pts[np.abs(dist) <= max(3.0 * rms, 0.5)]
    if len(pts) < MIN_ON_PLANE_FRAC * inside:
        raise PlaneNotSeen(
            f"{len(pts)} of the {inside} depth pixels inside the base plate's predicted faces"
            f" lie on one plane (at least {MIN_ON_PLANE_FRAC:.0%} needed): the plate is not"
            " where the camera pose's first guess puts it, or something covers it"
        )
    n, d = _plane_of(pts)
    if d > 0:  # the side the camera (the origin) is on: n . 0 > d
        n, d = -n, -d
    _dist, rms = _off_plane(pts, n, d)
    spread = pts - pts.mean(axis=0)
    # A tilt's standard error: the scatter over the points' lever about the centre, per axis.
    lever = np.sqrt(np.linalg.eigvalsh(spread.T @ spread / len(pts))[1:].min())
    return PlaneSeen(n, float(d), rms, len(pts), rms / (lever * math.sqrt(len(pts))))


def _plane_of(pts: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """Least-squares plane (unit normal, offset) of N x 3 points."""
    c = pts.mean(axis=0)
    _u, _s, vt = np.linalg.svd(pts - c, full_matrices=False)
    n = vt[2]
    return n, float(n @ c)


def _off_plane(
    pts: NDArray[np.float64], n: NDArray[np.float64], d: float
) -> tuple[NDArray[np.float64], float]:
    """Each point's signed distance from the plane ``n . p = d``, and their RMS."""
    dist = pts @ n - d
    return dist, math.sqrt(float(np.mean(dist * dist)))


def _points_inside(view: DepthView, faces_mm: Sequence[NDArray[np.float64]]) -> NDArray:
    """Camera-frame points (mm) of the valid depth pixels inside the faces' images."""
    k = view.intrinsics
    h, w = view.depth.shape
    mask = np.zeros((h, w), np.uint8)
    for face in faces_mm:
        if np.any(face[:, 2] <= 0):
            continue
        if np.abs(face[:, :2] / face[:, 2:]).max() > MAX_FIELD:
            continue  # outside the lens's field, where its distortion model means nothing
        uv = k.project_px(face)
        cv2.fillConvexPoly(mask, np.round(uv * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    v, u = np.nonzero(mask & (view.depth > 0))
    z = view.z_mm(u, v)
    xn, yn = k.rays(u.astype(np.float64), v.astype(np.float64))
    return np.stack([xn * z, yn * z, z], axis=1)
