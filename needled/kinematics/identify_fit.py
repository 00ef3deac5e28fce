"""Robot identification: a least-squares fit of what the camera saw at a sweep's stops.

Model: the camera sees marker i at stop k at ``kappa * (R p + t)``, where p is the marker
as the URDF places it on its body, moved by its offset ``d_i`` (its own frame), at the joint
values ``q_c = sign * step * s_c * (count - z_c)`` of each channel c (step pitch scale s_c,
zero count z_c), and (R, t) is the camera's pose. Unknowns: every d_i, s_c, z_c, the pose
and, without a calibrated camera, its scale kappa.

What the data cannot tell apart is named, not guessed: a joint's zero and the offsets of
the markers it carries along its axis move the images identically (and so do the camera's
pose and the base's markers). Those directions are held by the prior that a marker sits
within its placement tolerance of its URDF place, so they stay as uncertain as that prior
says; the fit reports them. Without a calibrated camera the length reference is the
configured step pitch (their mean scale is held at 1) instead of the board.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray
from scipy.optimize import least_squares

from needled.kinematics.base_plate import across
from needled.kinematics.model import RobotModel
from needled.kinematics.steps import StepModel

# Measurement error of a marker point averaged over a stop's frames (mm, 1 sigma): across
# the image and along the depth axis (the D435's depth is ~5x noisier than its pixels).
SIGMA_XY_MM = 0.08
SIGMA_Z_MM = 0.3
# The prior on a revolute joint's placement shift (mm, 1 sigma per axis; an estimate: a
# bearing seat in a printed part; the simulator draws its origins 0.2 mm per axis).
ORIGIN_SHIFT_SIGMA_MM = 0.5


@dataclass(frozen=True)
class Stop:
    """One stop of a sweep: the MCU's counts and the marker points seen (camera frame, mm).
    ``segment``: per channel, how many lost steps were found before this stop (its zero,
    and a coupled carriage's skew, are fitted anew after each)."""

    counts: Mapping[int, int]
    points_mm: Mapping[str, NDArray[np.float64]]
    segment: Mapping[int, int] = field(default_factory=dict)


@dataclass(frozen=True)
class FitResult:
    offsets_mm: dict[str, NDArray[np.float64]]
    offsets_std_mm: dict[str, NDArray[np.float64]]
    pitch_scale: dict[str, float]  # by joint
    pitch_std: dict[str, float]
    # Each actuated joint's placement rotation (rotation vector, rad), by joint.
    origin_rotations_rad: dict[str, NDArray[np.float64]]
    origin_std_rad: dict[str, NDArray[np.float64]]
    # A revolute joint's placement shift (mm, in its placement's frame), by joint.
    origin_shifts_mm: dict[str, NDArray[np.float64]]
    origin_shift_std_mm: dict[str, NDArray[np.float64]]
    zero_counts: dict[int, float]
    camera_scale: float
    residual_rms_mm: float
    residual_max_mm: float
    per_marker_rms_mm: dict[str, float]
    points: int
    unobservable: list[str]
    camera_R: NDArray[np.float64]
    camera_t_mm: NDArray[np.float64]
    x: NDArray[np.float64]  # every parameter (IdentificationFit.predict_mm takes it)


@dataclass(frozen=True)
class BasePlane:
    """The base plate's top as the depth camera saw it: the plane ``normal . p = offset_mm``
    in the camera frame; the same plate in the base's own frame (the URDF's): its upward
    normal and a point on it (mm); each one's 1-sigma (the tilt about each axis across the
    normal, rad; the offset, mm). The base carries one marker, which fixes its place but
    leaves its tilt to the placement prior (Ref_0's 0.3 mm over its ~0.2 m from the axis,
    and about the line to it not even that) and its height to Ref_0's 0.3 mm: the plate's
    plane gives both."""

    normal: NDArray[np.float64]
    offset_mm: float
    normal_robot: NDArray[np.float64]
    point_robot_mm: NDArray[np.float64]
    sigma_rad: float
    sigma_mm: float


@dataclass(frozen=True)
class BaseOutline:
    """The base plate's outline as the colour camera saw it (its edges, on the plane the
    depth gave): the plate's pose, robot -> camera (rotation; translation, mm); the plate's
    centre and upward normal in the robot frame (mm; unit); each one's 1-sigma (its place
    across its up, mm; its turn about it, rad). The base's one marker leaves both to its
    placement prior (Ref_0's 0.3 mm, and the turn that over its ~0.2 m from the axis)."""

    rotation: NDArray[np.float64]
    translation_mm: NDArray[np.float64]
    centre_robot_mm: NDArray[np.float64]
    up_robot: NDArray[np.float64]
    sigma_mm: float
    sigma_rad: float


class IdentificationRefused(ValueError):
    """The data do not make an identification, with the reason."""


class _Layout:
    def __init__(
        self,
        markers: Sequence[str],
        channels: Sequence[int],
        free_scale: bool,
        segments: Mapping[int, int] | None = None,
        coupled: frozenset[int] = frozenset(),
        shifted: Sequence[int] = (),
    ) -> None:
        self.markers = list(markers)
        self.channels = list(channels)
        self.free_scale = free_scale
        m, c = len(self.markers), len(self.channels)
        self.i_pitch = 3 * m
        self.i_zero = 3 * m + c
        self.i_pose = 3 * m + 2 * c
        self.i_scale = self.i_pose + 6
        self.i_tilt = self.i_scale + (1 if free_scale else 0)
        # After a lost step: the channel's zero moves, and a coupled carriage (one of its two
        # motors lost it) yaws; one parameter each per segment after the first.
        self.extra: dict[tuple[int, int, str], int] = {}
        # A revolute joint's placement is shifted too: where its axis is sets every point it
        # turns (translation along a slide's axis is its zero; across it, its markers').
        self.i_shift = self.i_tilt + 3 * c
        self.shifted = [ch for ch in self.channels if ch in shifted]
        i = self.i_shift + 3 * len(self.shifted)
        for ch in self.channels:
            for seg in range(1, (segments or {}).get(ch, 1)):
                for kind in ("zero", "skew") if ch in coupled else ("zero",):
                    self.extra[(ch, seg, kind)] = i
                    i += 1
        self.n = i

    def names(self, joint_of: Mapping[int, str]) -> list[str]:
        out = [f"{n} offset {a}" for n in self.markers for a in "xyz"]
        out += [f"{joint_of[c]} pitch" for c in self.channels]
        out += [f"{joint_of[c]} zero" for c in self.channels]
        out += [f"camera {k}" for k in ("rx", "ry", "rz", "x", "y", "z")]
        out += ["camera scale"] if self.free_scale else []
        out += [f"{joint_of[c]} origin r{a}" for c in self.channels for a in "xyz"]
        out += [f"{joint_of[c]} origin {a}" for c in self.shifted for a in "xyz"]
        return out + [f"{joint_of[c]} {kind} after loss {s}" for (c, s, kind) in self.extra]


class IdentificationFit:
    def __init__(
        self,
        robot: RobotModel,
        steps: StepModel,
        placement_sigma_mm: float,
        free_scale: bool,
    ) -> None:
        self.robot = robot
        self.steps = steps
        self.sigma_place = placement_sigma_mm
        # A private copy of the model whose actuated joints' placements the fit rotates (an
        # origin's rotation, which also tilts the joint's axis).
        self._model = pin.Model(robot.model)
        self._data = self._model.createData()
        self._joint_ids = [
            self._model.getJointId(steps.channels[c].joint) for c in sorted(steps.channels)
        ]
        self._placements = [pin.SE3(self._model.jointPlacements[j]) for j in self._joint_ids]
        self._frames = {n: robot.model.getFrameId(m.frame) for n, m in robot.markers.items()}
        self._coupled = frozenset(c for c, s in steps.channels.items() if len(s.motors) > 1)
        self._free_scale = free_scale
        self._shifted = [
            c
            for c in sorted(steps.channels)
            if robot.joints[steps.channels[c].joint].kind == "revolute"
        ]
        # A sweep of the motors places only the markers no passive joint moves: the needle
        # hub's rides the hand's insertion (and no needle is in the guides to identify).
        actuated = {s.joint for s in steps.channels.values()}
        passive = [j for j in robot.joints if j not in actuated]
        self.markers = sorted(set(robot.markers) - robot.markers_moved_by(passive))
        self.layout = _Layout(
            self.markers, sorted(steps.channels), free_scale, shifted=self._shifted
        )
        self.base_plane: BasePlane | None = None
        self.base_outline: BaseOutline | None = None

    def use_segments(self, stops: Sequence[Stop]) -> None:
        """Lay the parameters out for the stops' segments (lost steps found in them)."""
        segments = {
            c: 1 + max((s.segment.get(c, 0) for s in stops), default=0) for c in self.steps.channels
        }
        self.layout = _Layout(
            self.markers,
            sorted(self.steps.channels),
            self._free_scale,
            segments,
            self._coupled,
            self._shifted,
        )

    # ------------------------------------------------------------------ model
    def _joints(self, x: NDArray[np.float64], stop: Stop) -> dict[str, float]:
        lay, out = self.layout, {}
        for k, c in enumerate(lay.channels):
            spec = self.steps.channels[c]
            s, z = x[lay.i_pitch + k], x[lay.i_zero + k]
            seg = stop.segment.get(c, 0)
            if seg:
                z += x[lay.extra[(c, seg, "zero")]]
            out[spec.joint] = spec.sign * spec.step * s * (stop.counts[c] - z)
        return out

    def pose(self, model: pin.Model, x: NDArray[np.float64], stop: Stop) -> NDArray[np.float64]:
        """``model`` (this fit's copy, or a copy of it) with the actuated joints' placements
        as ``x`` turns them at ``stop``; returns the configuration of ``stop``'s counts."""
        lay = self.layout
        for k, jid in enumerate(self._joint_ids):
            r = pin.exp3(x[lay.i_tilt + 3 * k : lay.i_tilt + 3 * k + 3])
            c = lay.channels[k]
            seg = stop.segment.get(c, 0)
            if seg and (c, seg, "skew") in lay.extra:
                r = r @ pin.exp3(np.array([0.0, 0.0, x[lay.extra[(c, seg, "skew")]]]))
            model.jointPlacements[jid] = self._placements[k] * pin.SE3(r, self._shift_m(x, c))
        return np.asarray(self.robot.q_from_joints(self._joints(x, stop)), dtype=np.float64)

    def _shift_m(self, x: NDArray[np.float64], channel: int) -> NDArray[np.float64]:
        """The shift of ``channel``'s joint placement (m; zero where it is not freed)."""
        lay = self.layout
        if channel not in lay.shifted:
            return np.zeros(3)
        i = lay.i_shift + 3 * lay.shifted.index(channel)
        return np.asarray(x[i : i + 3] / 1000.0)

    def to_camera_mm(self, x: NDArray[np.float64], p_m: NDArray[np.float64]) -> NDArray:
        """A point of the robot frame (m) where the fitted camera sees it (mm)."""
        lay = self.layout
        rot = pin.exp3(x[lay.i_pose : lay.i_pose + 3])
        kappa = x[lay.i_scale] if lay.free_scale else 1.0
        return np.asarray(kappa * (rot @ (p_m * 1000.0) + x[lay.i_pose + 3 : lay.i_pose + 6]))

    def predict_mm(self, x: NDArray[np.float64], stop: Stop) -> dict[str, NDArray[np.float64]]:
        model, d = self._model, self._data
        pin.forwardKinematics(model, d, self.pose(model, x, stop))
        out = {}
        for i, name in enumerate(self.layout.markers):
            if name not in stop.points_mm:
                continue
            placement = pin.updateFramePlacement(model, d, self._frames[name])
            p_m = placement.rotation @ (x[3 * i : 3 * i + 3] / 1000.0) + placement.translation
            out[name] = self.to_camera_mm(x, p_m)
        return out

    def model_copy(self) -> pin.Model:
        """A copy of this fit's model, for :meth:`pose` (its other placements its own)."""
        return pin.Model(self._model)

    def _residuals(self, x: NDArray[np.float64], stops: Sequence[Stop], x0: NDArray) -> NDArray:
        lay = self.layout
        res = []
        w = np.array([1 / SIGMA_XY_MM, 1 / SIGMA_XY_MM, 1 / SIGMA_Z_MM])
        for stop in stops:
            pred = self.predict_mm(x, stop)
            for name, p in pred.items():
                res.append((p - stop.points_mm[name]) * w)
        res.append(self._base_residual(x))
        prior = [x[: 3 * len(lay.markers)] / self.sigma_place]
        prior.append((x[lay.i_pitch : lay.i_zero] - 1.0) / 0.05)
        prior.append((x[lay.i_zero : lay.i_pose] - x0[lay.i_zero : lay.i_pose]) / 5.0)
        prior.append(x[lay.i_tilt : lay.i_tilt + 3 * len(lay.channels)] / math.radians(0.5))
        prior.append(x[lay.i_shift : lay.i_shift + 3 * len(lay.shifted)] / ORIGIN_SHIFT_SIGMA_MM)
        for (_c, _s, kind), i in lay.extra.items():
            # Loose: a lost step moves a zero by 0.5-1 step, a carriage's yaw by ~4 mrad.
            prior.append(np.array([x[i] / (2.0 if kind == "zero" else 0.02)]))
        if lay.free_scale:
            # The length reference: the configured pitch, on average over the channels.
            mean_pitch = float(np.mean(x[lay.i_pitch : lay.i_zero]))
            prior.append(np.array([(mean_pitch - 1.0) / 1e-5]))
        return np.concatenate([np.concatenate(res), *prior])

    def _base_residual(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """The base plate as the fitted camera pose places it, against what the camera saw
        of it, in sigmas: its normal across the plane's (two), its point off the plane
        (one); its centre across its up, its turn about it (two, one); none of what was
        not seen."""
        out = []
        if (plane := self.base_plane) is not None:
            tilt, height = self.base_plane_miss(x)
            out += [*(tilt / plane.sigma_rad), height / plane.sigma_mm]
        if (outline := self.base_outline) is not None:
            shift_mm, turn_rad = self.base_outline_miss(x)
            out += [*(shift_mm / outline.sigma_mm), turn_rad / outline.sigma_rad]
        return np.array(out)

    def base_outline_miss(self, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
        """How the camera pose of ``x`` places the base plate against its outline seen: its
        centre's miss across its up (two components, mm), its turn about its up (rad)."""
        seen = self.base_outline
        assert seen is not None
        i = self.layout.i_pose
        centre_mm = self.to_camera_mm(x, seen.centre_robot_mm / 1000.0)
        # In the plate's frame as seen: components across its up.
        miss = seen.rotation.T @ (
            centre_mm - seen.rotation @ seen.centre_robot_mm - seen.translation_mm
        )
        turn = float(pin.log3(seen.rotation.T @ pin.exp3(x[i : i + 3])) @ seen.up_robot)
        return across(seen.up_robot) @ miss, turn

    def base_plane_miss(self, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
        """How the camera pose of ``x`` places the base plate against the plane seen: its
        normal's components across the seen one (rad), its point's distance off it (mm)."""
        seen = self.base_plane
        assert seen is not None
        i = self.layout.i_pose
        predicted = pin.exp3(x[i : i + 3]) @ seen.normal_robot
        point_mm = self.to_camera_mm(x, seen.point_robot_mm / 1000.0)
        return across(seen.normal) @ predicted, float(seen.normal @ point_mm - seen.offset_mm)

    def camera_guess(self, stops: Sequence[Stop]) -> tuple[NDArray[np.float64], NDArray]:
        """The first guess of the camera's pose (rotation, translation mm: robot -> camera)
        the fit starts from (:meth:`initial`)."""
        x = self.initial(stops)
        i = self.layout.i_pose
        return pin.exp3(x[i : i + 3]), x[i + 3 : i + 6].copy()

    # ------------------------------------------------------------------ fit
    def initial(self, stops: Sequence[Stop]) -> NDArray[np.float64]:
        """Nominal model, the step model's zeros and a camera pose fitted (Kabsch) to the
        first stop with at least three markers seen."""
        lay = self.layout
        x = np.zeros(lay.n)
        x[lay.i_pitch : lay.i_zero] = 1.0
        for k, c in enumerate(lay.channels):
            x[lay.i_zero + k] = self.steps.channels[c].zero_offset_steps
        if lay.free_scale:
            x[lay.i_scale] = 1.0
        first = next((s for s in stops if len(s.points_mm) >= 3), None)
        if first is None:
            raise IdentificationRefused("no stop saw three markers")
        x[lay.i_pose : lay.i_pose + 6] = 0.0
        model_pts = self.predict_mm(x, first)  # camera at identity: the model's own frame
        names = sorted(model_pts)
        a = np.array([model_pts[n] for n in names])
        b = np.array([first.points_mm[n] for n in names])
        ca, cb = a.mean(axis=0), b.mean(axis=0)
        u, _s, vt = np.linalg.svd((a - ca).T @ (b - cb))
        dfix = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
        rot = vt.T @ dfix @ u.T
        x[lay.i_pose : lay.i_pose + 3] = pin.log3(rot)
        x[lay.i_pose + 3 : lay.i_pose + 6] = cb - rot @ ca
        return x

    def fit(self, stops: Sequence[Stop], max_residual_mm: float) -> FitResult:
        if len(stops) < 8:
            raise IdentificationRefused(f"{len(stops)} stops; at least 8 needed")
        self.use_segments(stops)
        x0 = self.initial(stops)
        sol = least_squares(
            self._residuals, x0, args=(stops, x0), method="trf", loss="soft_l1", f_scale=3.0
        )
        x = sol.x
        lay = self.layout
        # Data residuals in mm (unweighted), per marker.
        errs: dict[str, list[float]] = {n: [] for n in lay.markers}
        for stop in stops:
            for name, p in self.predict_mm(x, stop).items():
                errs[name].append(float(np.linalg.norm(p - stop.points_mm[name])))
        flat = [e for v in errs.values() for e in v]
        rms = math.sqrt(float(np.mean(np.square(flat))))
        _refuse_a_misfit(rms, max_residual_mm)
        jac = sol.jac
        n_data = len(flat) * 3 + len(self._base_residual(x))
        unobservable = self._null_directions(jac[:n_data], self.layout.names(self.joint_of()))
        dof = max(n_data - lay.n, 1)
        chi2 = float(np.sum(sol.fun[:n_data] ** 2)) / dof
        cov = np.linalg.pinv(jac.T @ jac) * max(chi2, 1.0)
        std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        joint_of = self.joint_of()
        return FitResult(
            offsets_mm={n: x[3 * i : 3 * i + 3].copy() for i, n in enumerate(lay.markers)},
            offsets_std_mm={n: std[3 * i : 3 * i + 3].copy() for i, n in enumerate(lay.markers)},
            pitch_scale={
                joint_of[c]: float(x[lay.i_pitch + k]) for k, c in enumerate(lay.channels)
            },
            pitch_std={
                joint_of[c]: float(std[lay.i_pitch + k]) for k, c in enumerate(lay.channels)
            },
            origin_rotations_rad=_triples(x, lay.i_tilt, lay.channels, joint_of),
            origin_std_rad=_triples(std, lay.i_tilt, lay.channels, joint_of),
            origin_shifts_mm=_triples(x, lay.i_shift, lay.shifted, joint_of),
            origin_shift_std_mm=_triples(std, lay.i_shift, lay.shifted, joint_of),
            zero_counts={c: float(x[lay.i_zero + k]) for k, c in enumerate(lay.channels)},
            camera_scale=float(x[lay.i_scale]) if lay.free_scale else 1.0,
            residual_rms_mm=rms,
            residual_max_mm=max(flat),
            per_marker_rms_mm={
                n: math.sqrt(float(np.mean(np.square(v)))) for n, v in errs.items() if v
            },
            points=len(flat),
            unobservable=unobservable,
            camera_R=pin.exp3(x[lay.i_pose : lay.i_pose + 3]),
            camera_t_mm=x[lay.i_pose + 3 : lay.i_pose + 6].copy(),
            x=x.copy(),
        )

    def joint_of(self) -> dict[int, str]:
        return {c: s.joint for c, s in self.steps.channels.items()}

    def implied_zero(self, x: NDArray[np.float64], stop: Stop, channel: int) -> float | None:
        """The zero count of ``channel`` that would best explain what the camera saw at
        ``stop``, every other parameter as fitted (one Gauss-Newton step from the fit's own,
        weighted as the fit weighs): a step lost that no segment holds shows as a jump of
        it. None where the channel moves no marker seen at that stop."""
        lay = self.layout
        i = lay.i_zero + lay.channels.index(channel)
        base = self.predict_mm(x, stop)
        shifted = x.copy()
        shifted[i] += 1.0
        moved = self.predict_mm(shifted, stop)
        w = np.array([1 / SIGMA_XY_MM, 1 / SIGMA_XY_MM, 1 / SIGMA_Z_MM])
        jac = np.concatenate([(moved[n] - base[n]) * w for n in base]) if base else np.zeros(0)
        if float(jac @ jac) < 1e-6:
            return None
        res = np.concatenate([(stop.points_mm[n] - base[n]) * w for n in base])
        zero = float(x[i])
        seg = stop.segment.get(channel, 0)
        if seg:
            zero += float(x[lay.extra[(channel, seg, "zero")]])
        return zero + float(jac @ res) / float(jac @ jac)

    @staticmethod
    def _null_directions(jac: NDArray[np.float64], names: list[str]) -> list[str]:
        """The parameter combinations the data alone do not determine, each named by the
        parameters that weigh most in it."""
        scale = np.linalg.norm(jac, axis=0)
        scale[scale == 0] = 1.0
        _u, s, vt = np.linalg.svd(jac / scale, full_matrices=False)
        out = []
        for k in np.nonzero(s < 1e-6 * s[0])[0]:
            v = vt[k] / scale
            v /= np.linalg.norm(v)
            top = np.argsort(-np.abs(v))[:4]
            out.append(" ~ ".join(names[i] for i in top if abs(v[i]) > 0.2))
        return out


def _triples(
    v: NDArray[np.float64], start: int, channels: Sequence[int], joint_of: Mapping[int, str]
) -> dict[str, NDArray[np.float64]]:
    """Three values per channel from ``start`` in ``v`` (an origin's rotation or shift, or
    their standard errors), by joint."""
    return {
        joint_of[c]: v[start + 3 * k : start + 3 * k + 3].copy() for k, c in enumerate(channels)
    }


def find_lost_steps(
    stops: Sequence[Stop],
    readings: Sequence[Mapping[str, float]],
    steps: StepModel,
    threshold_steps: float = 0.3,
    min_significance: float = 3.0,
) -> tuple[list[Stop], list[dict[str, object]]]:
    """Segment the stops at lost steps. The motors lose a step now and then, which shifts
    every later count against the rack; the camera's joint readings show it as a step in
    the zero they imply (count - reading / step) at a stop its channel moved to, beyond the
    smooth drift a nominal model's error gives (fitted away: quadratic in the count). A
    channel that did not move cannot have lost one.

    A step must be at least ``threshold_steps`` (one motor of a coupled pair losing one is
    half a step of the joint) and ``min_significance`` standard errors (see
    :func:`_largest_step`). 3, not 5: a loss missed bends its channel's pitch (5 missed 4
    of 6 on two robots, pitch RMS 0.61 %; 3 missed 2 and added 4 false, 0.17 %), while a
    false one only costs the fit one more zero. Comparing two neighbouring readings alone made ten
    false losses a sweep. Returns the stops with their segments and each loss found."""
    segments: list[dict[int, int]] = [{} for _ in stops]
    losses: list[dict[str, object]] = []
    for c, spec in steps.channels.items():
        ks = [k for k in range(len(stops)) if spec.joint in readings[k]]
        if len(ks) < 5:
            continue
        n = np.array([stops[k].counts[c] for k in ks], dtype=float)
        z = n - spec.sign * np.array([readings[k][spec.joint] for k in ks]) / spec.step
        seg = np.zeros(len(ks), dtype=int)
        for i, jump in _split_at_jumps(n, z, seg, threshold_steps, min_significance):
            losses.append(
                {"joint": spec.joint, "channel": c, "at_stop": ks[i], "jump_steps": round(jump, 3)}
            )
        _carry_segments(segments, c, ks, seg)
    out = [Stop(s.counts, s.points_mm, seg) for s, seg in zip(stops, segments, strict=True)]
    return out, losses


def find_lost_steps_in_fit(
    fit: IdentificationFit,
    stops: Sequence[Stop],
    x: NDArray[np.float64],
    threshold_steps: float = 0.3,
    min_significance: float = 3.0,
) -> tuple[list[Stop], list[dict[str, object]]]:
    """The steps lost that the readings hid, found again with the fitted model: each
    channel's zero implied at every stop (:meth:`IdentificationFit.implied_zero`) searched
    for jumps as :func:`find_lost_steps` searches the readings'. The readings come from the
    nominal model, whose error over a joint's travel is not quite quadratic: Joint_0's
    scattered half a step about it on seed 2000, which hid a step lost on the sweep's first
    move (significance 2.98 of 3); the fitted model's scatter is a tenth of that. Returns
    the stops segmented anew and each loss found."""
    segments = [dict(s.segment) for s in stops]
    losses: list[dict[str, object]] = []
    for c in fit.layout.channels:
        zs = [fit.implied_zero(x, s, c) for s in stops]
        ks = [k for k, z in enumerate(zs) if z is not None]
        if len(ks) < 5:
            continue
        n = np.array([stops[k].counts[c] for k in ks], dtype=float)
        z = np.array([zs[k] for k in ks], dtype=float)
        seg = np.array([segments[k].get(c, 0) for k in ks], dtype=int)
        before = seg.copy()
        for i, jump in _split_at_jumps(n, z, seg, threshold_steps, min_significance):
            losses.append(
                {
                    "joint": fit.steps.channels[c].joint,
                    "channel": c,
                    "at_stop": ks[i],
                    "jump_steps": round(jump, 3),
                    "found_by": "the fit",
                }
            )
        if not np.array_equal(seg, before):
            _carry_segments(segments, c, ks, seg)
    out = [Stop(s.counts, s.points_mm, seg) for s, seg in zip(stops, segments, strict=True)]
    return out, losses


def _carry_segments(segments: list[dict[int, int]], c: int, ks: list[int], seg: np.ndarray) -> None:
    """Channel ``c``'s segment at each stop: ``seg`` at the stops ``ks`` that read it, and at
    every other stop the one before it's (a stop that did not read the joint cannot show a
    loss)."""
    read = dict(zip(ks, seg.tolist(), strict=True))
    last = 0
    for k, segment in enumerate(segments):
        last = int(read.get(k, last))
        segment[c] = last


def _split_at_jumps(
    n: np.ndarray, z: np.ndarray, seg: np.ndarray, threshold_steps: float, min_significance: float
) -> list[tuple[int, float]]:
    """Split ``seg`` (in place) at each jump of the implied zeros ``z`` found, most
    significant first, up to eight: (index, the zero's step there) of each."""
    found = []
    for _ in range(8):
        step = _largest_step(n, z, seg, threshold_steps, min_significance)
        if step is None:
            break
        seg[step[0] :] += 1
        found.append(step)
    return found


def _refuse_a_misfit(rms_mm: float, max_residual_mm: float) -> None:
    if not math.isfinite(rms_mm) or rms_mm > max_residual_mm:
        raise IdentificationRefused(
            f"the model misses the camera by {rms_mm:.3f} mm RMS (limit {max_residual_mm} mm):"
            " a marker misread, the robot moved during a stop, or steps lost"
        )


def _zero_fit(n: np.ndarray, z: np.ndarray, seg: np.ndarray) -> tuple[np.ndarray, float]:
    """One zero per segment and a quadratic drift in the count, fitted to the implied
    zeros: (the segments' zeros, residual sum of squares)."""
    cols = [(seg == s).astype(float) for s in range(int(seg.max()) + 1)]
    design = np.column_stack([*cols, n / 100.0, (n / 100.0) ** 2])
    coef, *_ = np.linalg.lstsq(design, z, rcond=None)
    res = z - design @ coef
    return coef[: len(cols)], float(res @ res)


def _largest_step(
    n: np.ndarray,
    z: np.ndarray,
    seg: np.ndarray,
    threshold_steps: float,
    min_significance: float,
) -> tuple[int, float] | None:
    """The most significant new segment boundary in the implied zeros ``z`` (at counts
    ``n``): (index, the zero's step there), or None. Each candidate is the whole fit
    redone with the boundary, so the step is judged against the drift refitted around it
    (a local before/after mean took a drift along the sweep for a step, or hid one) and
    against the readings' scatter left by that fit (likelihood ratio: sqrt of the drop in
    the residual sum of squares over the residual variance)."""
    _zeros, rss0 = _zero_fit(n, z, seg)
    dof = len(n) - (int(seg.max()) + 2) - 2
    if dof < 3:
        return None
    best: tuple[int, float, float] | None = None
    for i in range(1, len(n)):
        if n[i] == n[i - 1] or seg[i] != seg[i - 1]:
            continue
        split = seg.copy()
        split[i:] += 1
        zeros, rss1 = _zero_fit(n, z, split)
        variance = max(rss1 / dof, 1e-12)
        significance = float(np.sqrt(max(rss0 - rss1, 0.0) / variance))
        jump = float(zeros[split[i]] - zeros[split[i] - 1])
        real = abs(jump) >= threshold_steps and significance >= min_significance
        if real and (best is None or significance > best[2]):
            best = (i, jump, significance)
    return None if best is None else (best[0], best[1])


def fit_segmented(
    fit: IdentificationFit, stops: Sequence[Stop], max_residual_mm: float
) -> tuple[FitResult, list[Stop], list[dict[str, object]]]:
    """The fit, and again where a step lost that the readings hid shows in the fitted model
    (segmented; up to twice); the limit on the residual is the last fit's. Returns the
    result, the stops as segmented and the losses the fit found."""
    result = fit.fit(stops, math.inf)
    found: list[dict[str, object]] = []
    for _ in range(2):
        resegmented, more = find_lost_steps_in_fit(fit, stops, result.x)
        if not more:
            break
        stops, found = resegmented, found + more
        result = fit.fit(stops, math.inf)
    _refuse_a_misfit(result.residual_rms_mm, max_residual_mm)
    return result, list(stops), found
