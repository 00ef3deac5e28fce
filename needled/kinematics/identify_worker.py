"""Identification's fits in a worker process: the sweep (``identify_fit.py``), then, where a
needle was held in the guides, the needle line on the robot the sweep identified
(``needle_line_fit.py``). Seconds of Python-heavy CPU that, in a thread, would hold the
GIL the daemon's camera and control loop need."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from needled.kinematics.identify_fit import (
    BaseOutline,
    BasePlane,
    FitResult,
    IdentificationFit,
    IdentificationRefused,
    Stop,
    fit_segmented,
)
from needled.kinematics.model import RobotModel
from needled.kinematics.needle_line_fit import NeedleLineFit, NeedleLineResult, NeedlePose
from needled.kinematics.steps import StepModel


@dataclass(frozen=True)
class NeedleRequest:
    """The hub marker seen at each push, and the needle's roll about its axis, by the index
    of the sweep stop it was held at."""

    hub_mm: Mapping[int, Sequence[NDArray[np.float64]]]
    roll_rad: Mapping[int, float]
    guide_sigma_mm: float
    max_residual_mm: float


@dataclass(frozen=True)
class SweepRequest:
    """What the sweep's fit is given: the URDF (path: the fit runs in a worker process),
    the step model, the markers' placement prior (mm, 1 sigma), whether the camera's scale
    is free (no camera calibration), the stops, and the misfit limit (mm RMS)."""

    urdf_path: str
    steps: StepModel
    placement_sigma_mm: float
    free_scale: bool
    stops: Sequence[Stop]
    max_residual_mm: float

    def new_fit(self, robot: RobotModel) -> IdentificationFit:
        return IdentificationFit(robot, self.steps, self.placement_sigma_mm, self.free_scale)


@dataclass(frozen=True)
class IdentifyOutcome:
    result: FitResult
    names: list[str]  # the sweep's parameters
    stops: list[Stop]  # as segmented
    losses_by_fit: list[dict[str, object]]
    needle: NeedleLineResult | None = None
    needle_refused: str = ""  # why a needle held gave no line
    # How the fitted camera pose places the base plate against the plane the depth camera
    # saw: its tilt off it (rad), its height off it (mm); None where none was seen.
    base_plane_miss: tuple[float, float] | None = None
    # And against its outline the colour camera saw: its centre's miss across its up (mm),
    # its turn about it (rad).
    base_outline_miss: tuple[float, float] | None = None


def identify_in_process(
    sweep: SweepRequest,
    needle: NeedleRequest | None = None,
    base_plane: BasePlane | None = None,
    base_outline: BaseOutline | None = None,
) -> IdentifyOutcome:
    """The sweep's fit (refused as a whole where it does not fit) and the needle line's (a
    needle line that does not fit is refused alone: the sweep's result stands).
    ``base_plane``, ``base_outline``: the base plate's plane as the depth camera saw it
    and its outline as the colour camera did, where they did."""
    fit = sweep.new_fit(RobotModel.load(sweep.urdf_path))
    fit.base_plane, fit.base_outline = base_plane, base_outline
    result, segmented, found = fit_segmented(fit, sweep.stops, sweep.max_residual_mm)
    names = fit.layout.names(fit.joint_of())
    plane_miss = outline_miss = None
    if base_plane is not None:
        tilt, height = fit.base_plane_miss(result.x)
        plane_miss = (float(np.linalg.norm(tilt)), height)
    if base_outline is not None:
        shift_mm, turn_rad = fit.base_outline_miss(result.x)
        outline_miss = (float(np.linalg.norm(shift_mm)), turn_rad)
    if needle is None:
        return IdentifyOutcome(
            result,
            names,
            segmented,
            found,
            base_plane_miss=plane_miss,
            base_outline_miss=outline_miss,
        )
    poses = [
        NeedlePose(segmented[k], list(hub), needle.roll_rad.get(k, 0.0))
        for k, hub in sorted(needle.hub_mm.items())
    ]
    try:
        line = NeedleLineFit(fit, result.x, needle.guide_sigma_mm, sweep.placement_sigma_mm).fit(
            poses, needle.max_residual_mm
        )
    except IdentificationRefused as exc:
        return IdentifyOutcome(
            result, names, segmented, found, None, str(exc), plane_miss, outline_miss
        )
    return IdentifyOutcome(result, names, segmented, found, line, "", plane_miss, outline_miss)
