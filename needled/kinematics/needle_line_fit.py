"""The needle's line identified: where a needle held in the guides really lies, from the
needle-hub marker at a few poses, the needle pushed to two depths or more at each.

The sweep (``identify_fit.py``) places the markers the carriages carry; no marker rides a
guide hole, so where each hole sits on its carriage is the sweep's blind spot, and a tenth
of a degree of the needle's turn across the tilt plane is too. The hub marker rides the
needle itself. At each pose the robot is the sweep's identified robot (its markers, pitch,
zeros, origins and camera pose) at the stop's counts; the model moves

- the top hole and the top chain's slide by ``top_mm`` (in the top middle carriage's frame),
- the bottom hole and its slide by ``bottom_mm`` (in the bottom middle carriage's frame),
- both slides turned by ``turn_rad`` about the carriages' x axis (the needle leaning across
  the tilt plane, which no joint of the design does),

settles the passive joints where a straight needle fits both holes, and puts the hub at the
push of each reading (a free parameter: the hand's push is not known).

What the hub cannot tell apart is held by priors, and named: the hub's offset on the needle
and the top hole's across the needle move the hub alike (both ride the top carriage after
the tilt), so they split what the hub shows in the ratio of their priors (the marker
placement prior; the holes' ``guide_sigma_mm``); along the needle a hole's place does not
matter, and the bottom hole's across the tilt plane is taken up by the passive bottom
slider. The hub's offset belongs to the test needle, not the robot: it is not kept.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from needled.kinematics.compensate import free_joints, settle_needle
from needled.kinematics.geometry import ROLES
from needled.kinematics.identify_fit import (
    SIGMA_XY_MM,
    SIGMA_Z_MM,
    IdentificationFit,
    IdentificationRefused,
    Stop,
)
from needled.kinematics.model import BOTTOM_GUIDE, TIP_1, TIP_2, TOP_GUIDE, move_guide_holes

HUB = ROLES["ins_top"]  # the needle-hub marker is named after the top chain's slide
# The slides the needle rides in each hole: each moves with its hole.
SLIDES = (ROLES["ins_top"], ROLES["ins_bot"])
N_FIXED = 10  # top (3), bottom (3), turn (1), hub offset (3)
# The turn's prior (rad): a few joints' origins of a tenth or two of a degree each.
TURN_SIGMA_RAD = 0.01


@dataclass(frozen=True)
class NeedlePose:
    """One pose with a needle in the guides: the sweep's stop there (its counts, its
    segment of lost steps) and the hub marker where the camera saw it at each push (camera
    frame, mm; at least two pushes)."""

    stop: Stop
    hub_mm: Sequence[NDArray[np.float64]]
    # The needle turned about its own axis from the URDF's hub place (rad): held the other
    # way round (pi), the hub's offset across the needle is reversed while the holes' are
    # not, which tells the two apart.
    roll_rad: float = 0.0


@dataclass(frozen=True)
class NeedleLineResult:
    top_mm: NDArray[np.float64]
    top_std_mm: NDArray[np.float64]
    bottom_mm: NDArray[np.float64]
    bottom_std_mm: NDArray[np.float64]
    turn_rad: float
    turn_std_rad: float
    hub_offset_mm: NDArray[np.float64]  # the test needle's hub marker (not kept)
    residual_rms_mm: float
    residual_max_mm: float
    poses: int
    readings: int
    unobservable: list[str]


class NeedleLineFit:
    def __init__(
        self,
        fit: IdentificationFit,
        x: NDArray[np.float64],
        guide_sigma_mm: float,
        hub_sigma_mm: float,
    ) -> None:
        robot = fit.robot
        if HUB not in robot.markers:
            raise IdentificationRefused("the URDF has no needle-hub marker: no needle line")
        self._fit, self._x = fit, x
        self.guide_sigma_mm, self.hub_sigma_mm = guide_sigma_mm, hub_sigma_mm
        self._model, self._base = fit.model_copy(), fit.model_copy()
        self._data = self._model.createData()
        m = self._model
        self._fids = [m.getFrameId(f) for f in (TOP_GUIDE, BOTTOM_GUIDE, TIP_1, TIP_2)]
        self._hub = m.getFrameId(robot.markers[HUB].frame)
        # The hub on its needle: its place in the needle's slide frame (the slide's axis, z,
        # is the needle's), which a roll turns about that axis.
        self._needle_jid = m.frames[self._hub].parentJoint
        self._hub_local = pin.SE3(m.frames[self._hub].placement)
        self._free = free_joints(robot)
        self._slide_q = robot.joints[SLIDES[0]].index_q

    # ------------------------------------------------------------------ model
    def _move_holes(self, p: NDArray[np.float64]) -> None:
        top, bottom = p[0:3].tolist(), p[3:6].tolist()
        move_guide_holes(self._model, self._base, SLIDES, top, bottom, float(p[6]))

    def _settled(self, pose: NeedlePose) -> NDArray[np.float64]:
        q = self._fit.pose(self._model, self._x, pose.stop)
        f = self._free
        q[f.index_q] = settle_needle(self._model, self._data, q, f.index_q, f.lo, f.hi, self._fids)
        return q

    def _hub_mm(
        self, q: NDArray[np.float64], push: float, offset_mm: NDArray, roll_rad: float = 0.0
    ) -> NDArray:
        q = q.copy()
        q[self._slide_q] = push
        pin.forwardKinematics(self._model, self._data, q)
        local = self._hub_local.translation + self._hub_local.rotation @ (offset_mm / 1e3)
        if roll_rad:
            local = pin.exp3(np.array([0.0, 0.0, roll_rad])) @ local
        at = self._data.oMi[self._needle_jid].act(local)
        return self._fit.to_camera_mm(self._x, np.asarray(at))

    def predict_mm(self, p: NDArray[np.float64], poses: Sequence[NeedlePose]) -> list[NDArray]:
        """The hub at every reading, camera frame (mm), for parameters ``p``."""
        self._move_holes(p)
        out, i = [], N_FIXED
        for pose in poses:
            q = self._settled(pose)
            for _ in pose.hub_mm:
                out.append(self._hub_mm(q, float(p[i]), p[7:10], pose.roll_rad))
                i += 1
        return out

    def _residuals(self, p: NDArray[np.float64], poses: Sequence[NeedlePose]) -> NDArray:
        w = np.array([1 / SIGMA_XY_MM, 1 / SIGMA_XY_MM, 1 / SIGMA_Z_MM])
        seen = [h for pose in poses for h in pose.hub_mm]
        res = [(a - b) * w for a, b in zip(self.predict_mm(p, poses), seen, strict=True)]
        prior = [p[0:6] / self.guide_sigma_mm, [p[6] / TURN_SIGMA_RAD], p[7:10] / self.hub_sigma_mm]
        return np.concatenate([*res, *map(np.asarray, prior)])

    def _initial(self, poses: Sequence[NeedlePose]) -> NDArray[np.float64]:
        """Holes as designed; each reading's push where the design's hub path passes
        nearest the hub seen (the path is straight: two pushes give it)."""
        p = np.zeros(N_FIXED + sum(len(pose.hub_mm) for pose in poses))
        self._move_holes(p)
        i = N_FIXED
        for pose in poses:
            q = self._settled(pose)
            a = self._hub_mm(q, 0.0, p[7:10], pose.roll_rad)
            b = self._hub_mm(q, 0.01, p[7:10], pose.roll_rad)
            per_m = (b - a) / 0.01
            for seen in pose.hub_mm:
                p[i] = float((seen - a) @ per_m / (per_m @ per_m))
                i += 1
        return p

    # ------------------------------------------------------------------ fit
    def fit(self, poses: Sequence[NeedlePose], max_residual_mm: float) -> NeedleLineResult:
        poses = [pose for pose in poses if len(pose.hub_mm) >= 2]
        if len(poses) < 3:
            raise IdentificationRefused(
                f"the needle-hub marker was seen at two pushes at {len(poses)} poses;"
                " at least 3 needed"
            )
        p0 = self._initial(poses)
        n_read = len(p0) - N_FIXED
        # Each push moves only its own reading: the Jacobian is mostly empty.
        sparsity = lil_matrix((3 * n_read + N_FIXED, len(p0)), dtype=int)
        sparsity[: 3 * n_read, :N_FIXED] = 1
        for r in range(n_read):
            sparsity[3 * r : 3 * r + 3, N_FIXED + r] = 1
        sparsity[3 * n_read :, :N_FIXED] = np.eye(N_FIXED, dtype=int)
        sol = least_squares(
            self._residuals,
            p0,
            args=(poses,),
            method="trf",
            jac_sparsity=sparsity,
            x_scale="jac",
            # A disc taken for the hub in one reading must not drag the line: readings off by
            # more than ~0.8 mm (the holes' clearance swings the hub ~0.5 mm) weigh less.
            loss="soft_l1",
            f_scale=10.0,
        )
        p = sol.x
        seen = [h for pose in poses for h in pose.hub_mm]
        pairs = zip(self.predict_mm(p, poses), seen, strict=True)
        errs = [float(np.linalg.norm(a - b)) for a, b in pairs]
        rms = math.sqrt(float(np.mean(np.square(errs))))
        if not math.isfinite(rms) or rms > max_residual_mm:
            raise IdentificationRefused(
                f"the needle line misses the hub by {rms:.3f} mm RMS (limit"
                f" {max_residual_mm} mm): the needle moved during a reading, or a disc of"
                " the hub's colour was taken for it"
            )
        jac = sol.jac.toarray() if hasattr(sol.jac, "toarray") else np.asarray(sol.jac)
        n_data = 3 * n_read
        # The guides' clearance scatters the needle a few tenths of a mm a load: the spread
        # the readings show, where it exceeds their own, widens the errors.
        chi2 = float(np.sum(sol.fun[:n_data] ** 2)) / max(n_data - len(p), 1)
        data, prior = jac[:n_data], jac[n_data:]
        cov = np.linalg.pinv(data.T @ data / max(chi2, 1.0) + prior.T @ prior)
        std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        return NeedleLineResult(
            top_mm=p[0:3].copy(),
            top_std_mm=std[0:3].copy(),
            bottom_mm=p[3:6].copy(),
            bottom_std_mm=std[3:6].copy(),
            turn_rad=float(p[6]),
            turn_std_rad=float(std[6]),
            hub_offset_mm=p[7:10].copy(),
            residual_rms_mm=rms,
            residual_max_mm=max(errs),
            poses=len(poses),
            readings=n_read,
            unobservable=[
                "the hub's offset on the needle ~ the top hole's across the needle (split by"
                " their priors)",
                "each hole along the needle (its place there does not move the line)",
                "the bottom hole across the tilt plane (the passive bottom slider takes it up)",
            ],
        )
