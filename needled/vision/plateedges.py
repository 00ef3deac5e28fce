"""The base plate's outline in the colour image: where the base is across its plate and how
it is turned about its up.

The plate's plane (needled/vision/baseplane.py) gives the base's tilt and height; its one
marker (Ref_0) leaves its place across the plate and its turn to that marker's placement
(hand-placed, ~0.3 mm). The plate is a machined part, and the base's frame is drawn from
it: its outer edges, ~0.26 m of sharp boundary between the plate's top and the drape
10 mm below, give that place to a fraction of a pixel each.

From a predicted pose (the plate placed by a camera pose a few millimetres off), each point
along the outline is searched for across the edge's image (the intensity profile along the
edge's normal, its steepest step of the plate's polarity, to a fraction of a pixel), kept
only where the depth along that profile shows nothing above the plate (an arm's bar, a
cable or a glove across the edge), and put on the plate's plane; a robust least-squares
fit of the plate's shift and turn in its plane to those points, repeated with the search
narrowed, gives the pose.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from needled.kinematics.base_plate import BasePlate, across, outline
from needled.vision.baseplane import DepthView, PlaneSeen

# A step across the edge weaker than this share of the median one found is not the edge
# (a shadowed stretch, or the profile ran past it).
MIN_STEP_FRAC = 0.3
# The fewest outline points a pose is fitted from: a few edges' worth.
MIN_POINTS = 60
# Priors (1 sigma) on the outline's scale against the model's (a camera calibration's
# focal error, a depth scale error; an uncalibrated camera's is ~0.5 %) and on how far
# outwards every edge reads (the edge's blur, the top's chamfer): loose.
SCALE_PRIOR_FRAC = 0.01
BIAS_PRIOR_MM = 1.0
# The outline's points: this far apart along its edges, and clear of the faces' corners (m).
OUTLINE_SPACING_M = 0.002
OUTLINE_CLEAR_M = 0.006
# The searches after the first (px): narrowed as the pose closes in.
NARROWER_SEARCH_PX = (6.0, 3.0, 3.0)
# Edge points that miss the outline fitted by more than this (RMS, mm) are not the plate's
# edges (the plate read 0.10-0.16 mm in tests; a guess 10 mm off, whose searches find other
# steps, 0.74).
MAX_RMS_MM = 0.3
# Tukey's biweight constant (95 % efficiency for Gaussian residuals).
TUKEY_C = 4.685
# Profile sampling along the edge's normal (pixels).
PROFILE_STEP_PX = 0.5
# Pixels each side of the found edge whose depth is not checked: the depth image's edge
# is blurred over a few pixels (its sensor is coarser than the colour one).
DEPTH_EDGE_PX = 4.0
# How far past that the depth is checked (pixels; ~3 mm at 0.45 m).
DEPTH_SPAN_PX = 6.0


@dataclass(frozen=True)
class EdgesFound:
    """Where the edge was found (camera frame, mm, on the plane) for the samples
    ``index`` of those asked."""

    points_mm: NDArray[np.float64]
    index: NDArray[np.intp]


@dataclass(frozen=True)
class InPlaneFit:
    """The plate's shift (robot frame, mm, in its plane) and turn about its up (rad, about
    the centre given) that bring the model's outline onto the points found; each one's
    1-sigma from the points' scatter; the residuals' RMS (mm) and how many points were
    used (those the robust fit kept)."""

    shift_mm: NDArray[np.float64]
    turn_rad: float
    scale_frac: float  # how much larger than the model the outline read (0.002: 0.2 %)
    bias_mm: float  # how far outwards every edge was found, besides
    sigma_mm: float
    sigma_rad: float
    rms_mm: float
    used: int


@dataclass(frozen=True)
class OutlineSeen:
    """The plate's pose (robot -> camera: rotation; translation, mm) its outline gave, its
    centre (robot frame, mm), the last round's fit, and how far its centre moved from where
    the first guess put it (mm)."""

    rotation: NDArray[np.float64]
    translation_mm: NDArray[np.float64]
    centre_mm: NDArray[np.float64]
    fit: InPlaneFit
    moved_mm: float


class OutlineNotSeen(ValueError):
    """The plate's outline could not be read, with the reason."""


def read_outline(
    views: Sequence[DepthView],
    plate: BasePlate,
    plane: PlaneSeen,
    rot: NDArray[np.float64],
    t_mm: NDArray[np.float64],
    search_px: float,
    gate_mm: float,
) -> OutlineSeen:
    """The outline of ``plate`` (its unshrunk faces) in the views' colour images, from a
    first guess of the pose (robot -> camera: ``rot``, ``t_mm``) laid on the plane seen;
    searched for within ``search_px`` first, then narrower."""
    points_m, outward = outline(plate, OUTLINE_SPACING_M, OUTLINE_CLEAR_M)
    points_mm = points_m * 1000.0
    centre_mm = np.mean(np.concatenate(plate.faces_m), axis=0) * 1000.0
    rot, t_mm = _onto_plane(rot, t_mm, plate.normal, centre_mm, plane)
    first_mm = rot @ centre_mm + t_mm
    fit = None
    for search in (search_px, *NARROWER_SEARCH_PX):
        # Only edges whose side face the camera cannot see: there the top's edge stands
        # against the drape below, not against the plate's own side.
        camera_mm = -rot.T @ t_mm
        hidden = np.einsum("ij,ij->i", camera_mm - points_mm, outward) < 0
        model_mm, out = points_mm[hidden], outward[hidden]
        found = find_edges(views, plane, model_mm @ rot.T + t_mm, out @ rot.T, search, gate_mm)
        at_mm = (found.points_mm - t_mm) @ rot  # back in the robot frame, as placed now
        fit = fit_in_plane(model_mm[found.index], out[found.index], at_mm, plate.normal, centre_mm)
        turn = pin.exp3(plate.normal * fit.turn_rad)
        t_mm = t_mm + rot @ (centre_mm + fit.shift_mm - turn @ centre_mm)
        rot = rot @ turn
    assert fit is not None
    if fit.rms_mm > MAX_RMS_MM:
        raise OutlineNotSeen(
            f"the edge points found miss the base plate's outline by {fit.rms_mm:.2f} mm RMS"
            f" (at most {MAX_RMS_MM}): not the plate's edges, or the first guess too far off"
        )
    moved = float(np.linalg.norm(rot @ centre_mm + t_mm - first_mm))
    return OutlineSeen(rot, t_mm, centre_mm, fit, moved)


def _onto_plane(
    rot: NDArray[np.float64],
    t_mm: NDArray[np.float64],
    up: NDArray[np.float64],
    centre_mm: NDArray[np.float64],
    plane: PlaneSeen,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The pose (robot -> camera) turned about the plate's centre by the least that lays its
    up along the plane's normal, then moved along that normal onto the plane."""
    up_cam = rot @ up
    axis = np.cross(up_cam, plane.normal)
    angle = math.atan2(float(np.linalg.norm(axis)), float(up_cam @ plane.normal))
    turn = pin.exp3(axis / max(float(np.linalg.norm(axis)), 1e-12) * angle)
    centre_cam = rot @ centre_mm + t_mm
    on_mm = centre_cam - (float(plane.normal @ centre_cam) - plane.offset_mm) * plane.normal
    rot = turn @ rot
    return rot, on_mm - rot @ centre_mm


def find_edges(
    views: Sequence[DepthView],
    plane: PlaneSeen,
    predicted_mm: NDArray[np.float64],
    outward: NDArray[np.float64],
    search_px: float,
    gate_mm: float,
) -> EdgesFound:
    """The outline points ``predicted_mm`` (N x 3, camera frame) searched for within
    ``search_px`` of their image across the edge, whose outward direction (away from the
    plate, in its plane) is ``outward`` (N x 3). The colour images are averaged; the first
    one's depth rules out what is covered."""
    coloured = [(v, v.colour) for v in views if v.colour is not None]
    if not coloured:
        raise OutlineNotSeen("no colour image came with the depth images")
    view = coloured[0][0]
    k = view.intrinsics
    grey = np.mean(
        [cv2.cvtColor(c, cv2.COLOR_BGR2GRAY).astype(np.float32) for _v, c in coloured], axis=0
    ).astype(np.float32)
    uv0 = k.project_px(predicted_mm)
    across = k.project_px(predicted_mm + outward) - uv0  # 1 mm outwards, in pixels
    across /= np.linalg.norm(across, axis=1, keepdims=True)
    # The profile runs past the search each side: its depth is checked beyond the edge.
    span_px = search_px + DEPTH_EDGE_PX + DEPTH_SPAN_PX
    t = np.arange(-span_px, span_px + 1e-9, PROFILE_STEP_PX)
    pu = (uv0[:, None, 0] + t[None, :] * across[:, None, 0]).astype(np.float32)
    pv = (uv0[:, None, 1] + t[None, :] * across[:, None, 1]).astype(np.float32)
    profile = cv2.remap(grey, pu, pv, cv2.INTER_LINEAR, borderValue=float("nan"))
    inside = np.isfinite(profile).all(axis=1)
    step = np.gradient(profile, axis=1)
    # The plate's side of the edge is brighter or darker than what is past it, alike all
    # round (one plate, one drape): the steps of the other sign are something else.
    contrast = profile[:, t > 2].mean(axis=1) - profile[:, t < -2].mean(axis=1)
    polarity = 1.0 if np.nanmedian(contrast) >= 0 else -1.0
    score = np.where(np.isfinite(step) & (np.abs(t) <= search_px), step * polarity, -np.inf)
    peak = np.argmax(score, axis=1)
    rows = np.arange(len(peak))
    strength = score[rows, peak]
    ok = inside & (np.abs(t[peak]) < search_px)
    if not ok.any():
        raise OutlineNotSeen("no edge step found across the base plate's predicted outline")
    ok &= strength >= MIN_STEP_FRAC * float(np.median(strength[ok]))
    lo = score[rows, np.maximum(peak - 1, 0)]
    hi = score[rows, np.minimum(peak + 1, len(t) - 1)]
    # The peak to a fraction of a step: the parabola through it and its neighbours (none
    # where a neighbour is past the search).
    with np.errstate(divide="ignore", invalid="ignore"):
        curve = lo - 2.0 * strength + hi
        frac = np.where(np.isfinite(curve) & (curve < 0), 0.5 * (lo - hi) / curve, 0.0)
    t_edge = t[peak] + np.clip(frac, -0.5, 0.5) * PROFILE_STEP_PX
    ok &= _uncovered(view, plane, pu, pv, t, t_edge, gate_mm)
    index = np.nonzero(ok)[0]
    u = uv0[index, 0] + t_edge[index] * across[index, 0]
    v = uv0[index, 1] + t_edge[index] * across[index, 1]
    return EdgesFound(_on_plane(view, plane, u, v), index)


def _uncovered(
    view: DepthView,
    plane: PlaneSeen,
    pu: NDArray[np.float32],
    pv: NDArray[np.float32],
    t: NDArray[np.float64],
    t_edge: NDArray[np.float64],
    gate_mm: float,
) -> NDArray[np.bool_]:
    """Per profile: nothing along it stands above the plate (every depth pixel at or past
    the plane, less the gate), and the plate's side of it is on the plane."""
    h, w = view.depth.shape
    ui = np.clip(np.round(pu).astype(np.intp), 0, w - 1)
    vi = np.clip(np.round(pv).astype(np.intp), 0, h - 1)
    z = view.z_mm(ui, vi)
    plane_z = _on_plane(view, plane, pu.astype(np.float64), pv.astype(np.float64))[..., 2]
    off = plane_z - z  # > 0: nearer the camera than the plate's top
    far = np.abs(t[None, :] - t_edge[:, None]) > DEPTH_EDGE_PX
    plate_side = far & (t[None, :] < t_edge[:, None])
    with np.errstate(invalid="ignore"):
        above = np.any(far & (off > gate_mm), axis=1)
        on = np.where(plate_side & np.isfinite(off), np.abs(off) <= gate_mm, False).sum(axis=1)
    seen = (plate_side & np.isfinite(off)).sum(axis=1)
    return np.asarray(~above & (on >= 0.5 * np.maximum(plate_side.sum(axis=1), 1)) & (seen > 0))


def _on_plane(
    view: DepthView, plane: PlaneSeen, u_px: NDArray[np.float64], v_px: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Where each pixel's ray meets the plane (camera frame, mm; shape of u + (3,))."""
    x, y = view.intrinsics.rays(u_px, v_px)
    ray = np.stack([x, y, np.ones_like(x)], axis=-1)
    return np.asarray(ray * (plane.offset_mm / (ray @ plane.normal))[..., None])


def fit_in_plane(
    model_mm: NDArray[np.float64],
    outward: NDArray[np.float64],
    found_mm: NDArray[np.float64],
    up: NDArray[np.float64],
    centre_mm: NDArray[np.float64],
) -> InPlaneFit:
    """The shift across ``up`` and turn about it (at ``centre_mm``) that bring the model's
    outline points ``model_mm`` (M x 3, with ``outward`` directions) onto where they were
    found (``found_mm``), all in one frame: along each point's outward direction only (an
    edge says nothing along itself); Tukey-weighted, so a wrong step found counts for
    nothing."""
    if len(model_mm) < MIN_POINTS:
        raise OutlineNotSeen(
            f"the base plate's edge was found at {len(model_mm)} points, at least"
            f" {MIN_POINTS} needed"
        )
    e1, e2 = across(up)
    lever = model_mm - centre_mm
    # Shift (2), turn, and a scale about the centre: a focal length or depth scale a few
    # tenths of a per cent off makes the outline read that much larger or smaller, which
    # opposite edges see as misses of opposite sign (a shift and turn cannot take them,
    # and the robust weights would drop one side's edge for them).
    jac = np.stack(
        [
            outward @ e1,
            outward @ e2,
            np.einsum("ij,ij->i", outward, np.cross(up, lever)),
            np.einsum("ij,ij->i", outward, lever),
            np.ones(len(model_mm)),
        ],
        axis=1,
    )
    miss = np.einsum("ij,ij->i", outward, found_mm - model_mm)
    # The scale and the edges' bias are nuisances, loosely held (an outline seen mostly
    # along two opposite edges cannot tell them apart; it still gives the shift and turn).
    prior = np.diag([0.0, 0.0, 0.0, 1.0 / SCALE_PRIOR_FRAC**2, 1.0 / BIAS_PRIOR_MM**2])
    sol, weight, noise = np.zeros(5), np.ones(len(miss)), 1.0
    for k in range(10):
        r = miss - jac @ sol
        noise = max(1.4826 * float(np.median(np.abs(r))), 1e-3)
        if k > 0:  # plain least squares first: a guess millimetres off misses everywhere
            u = r / (TUKEY_C * noise)
            weight = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        if np.count_nonzero(weight) < MIN_POINTS:
            raise OutlineNotSeen(
                f"the base plate's edge points found do not agree on one pose"
                f" ({np.count_nonzero(weight)} of {len(miss)} kept, at least {MIN_POINTS} needed)"
            )
        a = jac.T @ (jac * weight[:, None]) / noise**2 + prior
        sol = np.linalg.solve(a, jac.T @ (weight * miss) / noise**2)
    used = weight > 0
    r = (miss - jac @ sol)[used]
    rms = math.sqrt(float(np.mean(r * r)))
    info = jac[used].T @ jac[used] / max(rms, 1e-3) ** 2 + prior
    cov = np.linalg.inv(info)
    if np.linalg.cond(info) > 1e12 or min(cov[0, 0], cov[1, 1], cov[2, 2]) <= 0:
        raise OutlineNotSeen(
            "the base plate's edges found do not fix its place and turn (too few edges seen)"
        )
    return InPlaneFit(
        sol[0] * e1 + sol[1] * e2,
        float(sol[2]),
        float(sol[3]),
        float(sol[4]),
        math.sqrt(max(cov[0, 0], cov[1, 1])),
        math.sqrt(cov[2, 2]),
        rms,
        int(used.sum()),
    )
