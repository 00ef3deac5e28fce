"""Identification's worker-process job: the base plate's plane read from the depth images
taken at the sweep's first stop (needled/vision/baseplane.py) and its outline from their
colour images (needled/vision/plateedges.py), then the fits
(needled/kinematics/identify_worker.py) with the base's tilt, height, place and turn they
give. Here, not in the kinematics layer, because reading the plate is vision's."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needled.kinematics.base_plate import BasePlate, base_plate
from needled.kinematics.identify_fit import BaseOutline, BasePlane
from needled.kinematics.identify_worker import (
    IdentifyOutcome,
    NeedleRequest,
    SweepRequest,
    identify_in_process,
)
from needled.kinematics.model import RobotModel
from needled.vision.baseplane import DepthView, PlaneNotSeen, PlaneSeen, plate_plane
from needled.vision.plateedges import OutlineNotSeen, read_outline

# A plane read this far (rad) from where the first guess of the camera pose puts the plate
# is not the plate (something flat over it, a guess gone wrong): it is not used. The first
# guess misses by the nominal model's error, 4-8 mrad on the synthetic robots of the tests.
MAX_GUESS_MISS_RAD = 0.03


@dataclass(frozen=True)
class PlateRequest:
    views: Sequence[DepthView]
    margin_mm: float
    gate_mm: float
    sigma_floor_rad: float
    sigma_floor_mm: float
    # The outline's: how far (px) its edges are first searched for, the floors of its
    # place's and turn's sigmas (mm, rad).
    edge_search_px: float = 16.0
    edge_sigma_floor_mm: float = 0.1
    turn_sigma_floor_rad: float = 0.3e-3


def identify_with_plate(
    sweep: SweepRequest, needle: NeedleRequest | None, plate: PlateRequest | None
) -> tuple[IdentifyOutcome, dict[str, Any]]:
    """The fits, with the plate's plane where it was seen; and what the plate gave (or why
    nothing), for the identification's file."""
    seen, outline = None, None
    summary: dict[str, Any] = {"read": False, "why": "no depth images taken"}
    if plate is not None:
        seen, outline, summary = _seen_plate(sweep, plate)
    out = identify_in_process(sweep, needle, seen, outline)
    if out.base_plane_miss is not None:
        summary["fitted_tilt_miss_mrad"] = round(out.base_plane_miss[0] * 1e3, 3)
        summary["fitted_height_miss_mm"] = round(out.base_plane_miss[1], 3)
    if out.base_outline_miss is not None:
        summary["outline"]["fitted_place_miss_mm"] = round(out.base_outline_miss[0], 3)
        summary["outline"]["fitted_turn_miss_mrad"] = round(out.base_outline_miss[1] * 1e3, 3)
    return out, summary


def _seen_plate(
    sweep: SweepRequest, plate: PlateRequest
) -> tuple[BasePlane | None, BaseOutline | None, dict[str, Any]]:
    """The plate's plane, then its outline on that plane (where the plane was read)."""
    robot = RobotModel.load(sweep.urdf_path)
    rot, t_mm = sweep.new_fit(robot).camera_guess(sweep.stops)
    seen, plane, summary = _seen_plane(robot, rot, t_mm, plate)
    if seen is None or plane is None:
        return None, None, summary
    full = base_plate(robot, 0.0)
    assert full is not None  # the plane was read from its faces
    try:
        outline, summary["outline"] = _seen_outline(full, plane, rot, t_mm, plate)
    except OutlineNotSeen as exc:
        outline, summary["outline"] = None, {"read": False, "why": str(exc)}
    return seen, outline, summary


def _seen_outline(
    full: BasePlate,
    plane: PlaneSeen,
    rot: NDArray[np.float64],
    t_mm: NDArray[np.float64],
    plate: PlateRequest,
) -> tuple[BaseOutline, dict[str, Any]]:
    seen = read_outline(plate.views, full, plane, rot, t_mm, plate.edge_search_px, plate.gate_mm)
    fit = seen.fit
    sigma_mm = max(fit.sigma_mm, plate.edge_sigma_floor_mm)
    sigma_rad = max(fit.sigma_rad, plate.turn_sigma_floor_rad)
    return BaseOutline(
        seen.rotation, seen.translation_mm, seen.centre_mm, full.normal, sigma_mm, sigma_rad
    ), {
        "read": True,
        "points": fit.used,
        "rms_mm": round(fit.rms_mm, 3),
        "sigma_mm": round(sigma_mm, 3),
        "sigma_mrad": round(sigma_rad * 1e3, 3),
        "scale_pct": round(fit.scale_frac * 100.0, 3),
        "edge_bias_mm": round(fit.bias_mm, 3),
        "first_guess_miss_mm": round(seen.moved_mm, 3),
    }


def _seen_plane(
    robot: RobotModel, rot: NDArray[np.float64], t_mm: NDArray[np.float64], plate: PlateRequest
) -> tuple[BasePlane | None, PlaneSeen | None, dict[str, Any]]:
    faces = base_plate(robot, plate.margin_mm / 1000.0)
    if faces is None:
        return None, None, {"read": False, "why": "the URDF fixes no box to the base"}
    faces_mm = [(rot @ (c * 1000.0).T).T + t_mm for c in faces.faces_m]
    try:
        seen = plate_plane(plate.views, faces_mm, plate.gate_mm)
    except PlaneNotSeen as exc:
        return None, None, {"read": False, "why": str(exc)}
    guess_miss_rad = math.acos(min(1.0, float((rot @ faces.normal) @ seen.normal)))
    if guess_miss_rad > MAX_GUESS_MISS_RAD:
        why = (
            f"the plane read is {guess_miss_rad * 1e3:.1f} mrad from where the first guess of"
            f" the camera pose puts the plate (at most {MAX_GUESS_MISS_RAD * 1e3:.0f}): not"
            " taken for the plate"
        )
        return None, None, {"read": False, "why": why}
    sigma = max(seen.sigma_rad, plate.sigma_floor_rad)
    point_mm = np.mean(np.concatenate(faces.faces_m), axis=0) * 1000.0
    return (
        BasePlane(seen.normal, seen.offset_mm, faces.normal, point_mm, sigma, plate.sigma_floor_mm),
        seen,
        {
            "read": True,
            "frames": len(plate.views),
            "pixels": seen.pixels,
            "rms_mm": round(seen.rms_mm, 3),
            "sigma_mrad": round(sigma * 1e3, 3),
            "sigma_mm": plate.sigma_floor_mm,
            "first_guess_miss_mrad": round(guess_miss_rad * 1e3, 3),
        },
    )
