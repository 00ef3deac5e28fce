"""Identification's worker-process job: the base plate's plane read from the depth images
taken at the sweep's first stop (needled/vision/baseplane.py), then the fits
(needled/kinematics/identify_worker.py) with the base's tilt and height it gives. Here, not in the
kinematics layer, because reading the plate is vision's."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from needled.kinematics.base_plate import base_plate
from needled.kinematics.identify_fit import BasePlane
from needled.kinematics.identify_worker import (
    IdentifyOutcome,
    NeedleRequest,
    SweepRequest,
    identify_in_process,
)
from needled.kinematics.model import RobotModel
from needled.vision.baseplane import DepthView, PlaneNotSeen, plate_plane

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


def identify_with_plate(
    sweep: SweepRequest, needle: NeedleRequest | None, plate: PlateRequest | None
) -> tuple[IdentifyOutcome, dict[str, Any]]:
    """The fits, with the plate's plane where it was seen; and what the plate gave (or why
    nothing), for the identification's file."""
    seen, summary = (None, {"read": False, "why": "no depth images taken"})
    if plate is not None:
        seen, summary = _seen_plane(sweep, plate)
    out = identify_in_process(sweep, needle, seen)
    if out.base_plane_miss is not None:
        summary["fitted_tilt_miss_mrad"] = round(out.base_plane_miss[0] * 1e3, 3)
        summary["fitted_height_miss_mm"] = round(out.base_plane_miss[1], 3)
    return out, summary


def _seen_plane(
    sweep: SweepRequest, plate: PlateRequest
) -> tuple[BasePlane | None, dict[str, Any]]:
    robot = RobotModel.load(sweep.urdf_path)
    faces = base_plate(robot, plate.margin_mm / 1000.0)
    if faces is None:
        return None, {"read": False, "why": "the URDF fixes no box to the base"}
    rot, t_mm = sweep.new_fit(robot).camera_guess(sweep.stops)
    faces_mm = [(rot @ (c * 1000.0).T).T + t_mm for c in faces.faces_m]
    try:
        seen = plate_plane(plate.views, faces_mm, plate.gate_mm)
    except PlaneNotSeen as exc:
        return None, {"read": False, "why": str(exc)}
    guess_miss_rad = math.acos(min(1.0, float((rot @ faces.normal) @ seen.normal)))
    if guess_miss_rad > MAX_GUESS_MISS_RAD:
        return None, {
            "read": False,
            "why": f"the plane read is {guess_miss_rad * 1e3:.1f} mrad from where the first"
            f" guess of the camera pose puts the plate (at most {MAX_GUESS_MISS_RAD * 1e3:.0f}):"
            " not taken for the plate",
        }
    sigma = max(seen.sigma_rad, plate.sigma_floor_rad)
    point_mm = np.mean(np.concatenate(faces.faces_m), axis=0) * 1000.0
    return BasePlane(
        seen.normal, seen.offset_mm, faces.normal, point_mm, sigma, plate.sigma_floor_mm
    ), {
        "read": True,
        "frames": len(plate.views),
        "pixels": seen.pixels,
        "rms_mm": round(seen.rms_mm, 3),
        "sigma_mrad": round(sigma * 1e3, 3),
        "sigma_mm": plate.sigma_floor_mm,
        "first_guess_miss_mrad": round(guess_miss_rad * 1e3, 3),
    }
