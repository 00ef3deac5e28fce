"""Identification: the fit recovers an as-built robot from camera points at a sweep's stops
(synthetic points from the simulator's as-built model, noise added), names what it cannot
observe, refuses data that do not fit; the file is tied to its URDF and changes the model."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from needled.kinematics.compensate import free_joints, settle_needle
from needled.kinematics.identified import (
    Identification,
    IdentificationFileError,
    MarkerFix,
    NeedleLineFix,
    OriginFix,
    PitchFix,
    urdf_sha256,
    with_identified_steps,
)
from needled.kinematics.identify_fit import (
    BasePlane,
    IdentificationFit,
    IdentificationRefused,
    Stop,
    find_lost_steps,
)
from needled.kinematics.identify_worker import SweepRequest, identify_in_process
from needled.kinematics.model import DEFAULT_URDF, RobotModel
from needled.kinematics.needle_line import NeedleLine
from needled.kinematics.needle_line_fit import NeedleLineFit, NeedlePose
from needled.kinematics.service import Kinematics
from needled.kinematics.settings import KinematicsConfig
from needled.kinematics.steps import StepModel
from needled.procedure.identify_plate import PlateRequest, identify_with_plate
from needled.sim.asbuilt import AsBuilt, ChannelLayout, TrueNeedleLine, draw_as_built
from needled.sim.needle import SimNeedle, SimNeedleConfig
from needled.sim.optics import camera_pose
from needled.sim.render import SimRenderer
from needled.sim.settings import SimBuildConfig, SimCameraConfig
from needled.vision.baseplane import DepthView
from needled.vision.markers import MarkerModel

LAYOUT = [
    ChannelLayout("Joint_0", 1),
    ChannelLayout("Joint_1_1", 2),
    ChannelLayout("Joint_1_2", 2),
    ChannelLayout("Joint_3_1", 1),
]
HALF = {0: 170, 1: 56, 2: 56, 3: 50}


def _plan(rng: np.random.Generator) -> list[dict[int, int]]:
    out = [{0: 0, 1: 0, 2: 0, 3: 0}]
    frac = {0: 0.6, 1: 0.85, 2: 0.85, 3: 0.85}
    for c in range(4):
        for f in (-1, -0.6, -0.2, 0.25, 0.65, 1.0):
            out.append({**{k: 0 for k in range(4)}, c: round(f * frac[c] * HALF[c])})
    out += [{c: int(rng.uniform(-0.6, 0.6) * HALF[c]) for c in range(4)} for _ in range(4)]
    return out


def _built(seed: int, **build: object) -> AsBuilt:
    return draw_as_built(
        SimBuildConfig(**build),
        SimCameraConfig(),
        DEFAULT_URDF.read_text(),
        LAYOUT,
        np.random.default_rng(seed),
    )


def _synthetic(seed: int, noise_mm: float, **build: object):  # type: ignore[no-untyped-def]
    built = _built(seed, **build)
    truth = MarkerModel(pin.buildModelFromXML(built.urdf_text), built.urdf_text)
    robot = RobotModel.load()
    steps = StepModel.from_config(KinematicsConfig(), robot)
    r_rc, t_rc = camera_pose(SimCameraConfig())
    rng = np.random.default_rng(seed + 100)
    zero = {0: 0.3, 1: -0.2, 2: 0.4, 3: 0.1}  # calibration's zeros, a fraction of a step off
    pitch = {c: float(np.mean(built.pitch_scale[c])) for c in range(4)}

    def true_mm(counts: dict[int, int]) -> dict[str, np.ndarray]:
        joints = {
            s.joint: s.sign * s.step * pitch[c] * (counts[c] - zero[c])
            for c, s in steps.channels.items()
        }
        return {n: ((p - t_rc) @ r_rc) * 1000.0 for n, p in truth.centres_m(joints).items()}

    stops = []
    for counts in _plan(rng):
        pts = {
            n: p + rng.normal(0.0, [noise_mm, noise_mm, 4 * noise_mm])
            for n, p in true_mm(counts).items()
        }
        stops.append(Stop(counts, pts))
    return robot, steps, stops, true_mm, pitch


@pytest.mark.parametrize("seed", [1, 7])
def test_the_fit_recovers_an_as_built_robot(seed: int) -> None:
    robot, steps, stops, true_mm, pitch = _synthetic(seed, 0.05)
    fit = IdentificationFit(robot, steps, 0.4, free_scale=False)
    # The needle-hub marker rides the hand's insertion: a sweep of the motors cannot place
    # it (its points in these stops are ignored), every other marker it does.
    assert set(fit.markers) == set(robot.markers) - {"Joint_4_1"}
    r = fit.fit(stops, max_residual_mm=0.5)
    assert r.residual_rms_mm < 0.3  # the injected noise: ~0.21 mm RMS in 3D
    assert "Joint_4_1" not in r.offsets_mm
    # What the identified model predicts the camera sees, against the truth (no noise).
    err = [
        np.linalg.norm(fit.predict_mm(r.x, s)[n] - true_mm(dict(s.counts))[n])
        for s in stops
        for n in fit.markers
    ]
    assert float(np.sqrt(np.mean(np.square(err)))) < 0.08
    for c, joint in ((0, "Joint_0"), (1, "Joint_1_1"), (2, "Joint_1_2"), (3, "Joint_3_1")):
        assert abs(r.pitch_scale[joint] / pitch[c] - 1.0) < 0.003, joint
    # The nominal model (no fit but the camera pose) misses by far more.
    x0 = fit.initial(stops)
    err0 = [
        np.linalg.norm(fit.predict_mm(x0, s)[n] - true_mm(dict(s.counts))[n])
        for s in stops
        for n in fit.markers
    ]
    assert float(np.sqrt(np.mean(np.square(err0)))) > 3 * float(np.sqrt(np.mean(np.square(err))))
    # Joint zeros against the markers they carry, along the joint's axis: named, not guessed.
    assert any("Joint_1_2 zero" in u and "Joint_1_2 offset x" in u for u in r.unobservable)


@pytest.mark.parametrize("seed", [1, 11, 13])
def test_the_base_plates_plane_gives_the_base_its_tilt_and_height(seed: int) -> None:
    """The base carries one marker: without the plate's plane the base's tilt against the
    camera is the placement prior's (3.6, 5.2, 7.2 mrad off on these robots); with it (seen
    to 1 mrad, 0.2 mm) it is the plate's, the base's height too, and the markers sit nearer
    their true places in the robot's own frame, where targets are given."""
    robot, steps, stops, true_mm, _pitch = _synthetic(seed, 0.05)
    r_rc, t_rc = camera_pose(SimCameraConfig())
    up = np.array([0.0, 0.0, 1.0])
    on_plate_m = np.array([0.0, 0.077, 0.010])  # a point of the URDF's base plate
    normal = r_rc.T @ up  # the base's up, in the camera frame
    offset_mm = float(normal @ (r_rc.T @ (on_plate_m - t_rc))) * 1000.0
    out = {}
    for seen in (False, True):
        fit = IdentificationFit(robot, steps, 0.4, free_scale=False)
        if seen:
            fit.base_plane = BasePlane(normal, offset_mm, up, on_plate_m * 1000.0, 1e-3, 0.2)
        r = fit.fit(stops, max_residual_mm=0.5)
        tilt = math.acos(min(1.0, float((r.camera_R @ up) @ normal)))
        # The base's origin where the fit puts it, against where it is (mm, along its up).
        height = float(up @ (r_rc @ (r.camera_t_mm / 1000.0) + t_rc)) * 1000.0
        err = [
            np.linalg.norm(
                r.camera_R.T @ (fit.predict_mm(r.x, s)[n] - r.camera_t_mm)
                - (r_rc @ true_mm(dict(s.counts))[n] + t_rc * 1000.0)
            )
            for s in stops
            for n in fit.markers
        ]
        out[seen] = (tilt, height, float(np.sqrt(np.mean(np.square(err)))))
        if seen:
            across, off_mm = fit.base_plane_miss(r.x)
            assert float(np.linalg.norm(across)) == pytest.approx(tilt, abs=1e-6)
            assert abs(off_mm) < 0.3  # within ~1.5 of its sigma: Ref_0 pulls the other way
    assert out[False][0] > 1.5e-3, out  # the robots this test is for
    assert out[True][0] < 1.0e-3, out
    assert out[True][2] < out[False][2], out


def test_identification_reads_the_plate_from_rendered_depth() -> None:
    """The worker's job as identification runs it: the plate read from the simulated depth
    images (the renderer's, its own geometry) where a first guess of the pose puts it,
    and the fit's pose then tilted as the base truly is."""
    _robot, steps, stops, _true_mm, _pitch = _synthetic(11, 0.05)
    # The synthetic markers carry no depth scale error: nor may the plate's depth (a
    # camera's calibration takes it out of both alike; here it would put them 1.8 mm apart).
    cam = SimCameraConfig(depth_scale_error_frac=0.0)
    renderer = SimRenderer(cam, MarkerModel.from_urdf(DEFAULT_URDF), seed=4)
    views = []
    for k in range(3):
        f = renderer.render(k / 30.0, lambda _t: {}, seq=k)
        assert f.depth is not None
        views.append(DepthView(f.depth, f.intrinsics, f.depth_unit_mm, None, f.colour_bgr))
    plate = PlateRequest(views, 5.0, 6.0, 1e-3, 0.2)
    sweep = SweepRequest(str(DEFAULT_URDF), steps, 0.4, False, stops, 0.5)
    out, seen = identify_with_plate(sweep, None, plate)
    assert seen["read"] and seen["pixels"] > 50_000, seen
    assert seen["first_guess_miss_mrad"] < 30.0, seen
    assert out.base_plane_miss is not None and out.base_plane_miss[0] < 1e-3
    assert abs(out.base_plane_miss[1]) < 0.3, seen  # the height, within ~1.5 of its sigma
    r_rc, t_rc = camera_pose(cam)
    up = r_rc.T @ np.array([0.0, 0.0, 1.0])
    tilt = math.acos(min(1.0, float((out.result.camera_R @ [0.0, 0.0, 1.0]) @ up)))
    assert tilt < 1.0e-3, (tilt, seen)  # 5.2 mrad without the plate (the test above)
    # The outline: the base's place across its plate and its turn, which Ref_0 alone left
    # off (its placement error) by what the plane-only fit below shows.
    assert seen["outline"]["read"] and seen["outline"]["points"] > 150, seen
    plane_only, _seen = identify_with_plate(
        sweep,
        None,
        PlateRequest([dataclasses.replace(v, colour=None) for v in views], 5.0, 6.0, 1e-3, 0.2),
    )
    assert not _seen["outline"]["read"], _seen
    place_mm, turn_mrad = (
        _base_place_miss(o.result.camera_R, o.result.camera_t_mm, r_rc, t_rc)
        for o in (out, plane_only)
    )
    assert abs(turn_mrad[1]) > 1.5, turn_mrad  # 2.0 mrad off without the outline
    assert abs(turn_mrad[0]) < 0.5, (turn_mrad, seen)
    # 0.18 mm without the outline; 0.10 with it but Joint_0's axis held at its design place
    # (its as-built offset then pulls the camera pose off the plate).
    assert place_mm[0] < 0.05, (place_mm, seen)
    assert out.base_outline_miss is not None and out.base_outline_miss[0] < 0.2, seen
    # Depth from a camera tilted 5 degrees more than the markers say: not the plate.
    other = SimRenderer(
        SimCameraConfig(tilt_x_deg=cam.tilt_x_deg + 5.0),
        MarkerModel.from_urdf(DEFAULT_URDF),
        seed=4,
    )
    f = other.render(0.0, lambda _t: {}, seq=0)
    assert f.depth is not None
    odd = PlateRequest([DepthView(f.depth, f.intrinsics, f.depth_unit_mm)], 5.0, 6.0, 1e-3, 0.2)
    refused, why = identify_with_plate(sweep, None, odd)
    assert not why["read"] and "the plate is not where" in why["why"], why
    assert refused.base_plane_miss is None
    none, why = identify_with_plate(sweep, None, None)
    assert why == {"read": False, "why": "no depth images taken"}
    assert none.base_plane_miss is None


def _base_place_miss(
    rot: np.ndarray, t_mm: np.ndarray, r_rc: np.ndarray, t_rc: np.ndarray
) -> tuple[float, float]:
    """How far a camera pose (robot -> camera) puts the base's origin across its up from
    where it truly is (mm), and its turn about its up (mrad)."""
    true_rot = r_rc.T
    miss = true_rot.T @ (t_mm + true_rot @ t_rc * 1000.0)
    turn = float(pin.log3(true_rot.T @ rot)[2])
    return float(np.linalg.norm(miss[:2])), turn * 1e3


def test_data_that_do_not_fit_are_refused() -> None:
    robot, steps, stops, _true, _pitch = _synthetic(3, 0.05)
    # A marker taken for another in half the stops (their points swapped).
    bad = [
        Stop(
            s.counts, {**s.points_mm, "Ref_1": s.points_mm["Ref_2"], "Ref_2": s.points_mm["Ref_1"]}
        )
        if k % 2
        else s
        for k, s in enumerate(stops)
    ]
    with pytest.raises(IdentificationRefused, match="misses the camera by"):
        IdentificationFit(robot, steps, 0.4, free_scale=False).fit(bad, max_residual_mm=0.5)
    with pytest.raises(IdentificationRefused, match="at least 8"):
        IdentificationFit(robot, steps, 0.4, free_scale=False).fit(stops[:5], max_residual_mm=0.5)


def _needle_poses(  # type: ignore[no-untyped-def]
    seed: int, fit: IdentificationFit, n: int, rng: np.random.Generator, reversed_half: bool
):
    """A needle held in the guides at ``n`` poses of the as-built robot ``seed`` (every other
    one the other way round, with ``reversed_half``), pushed to two depths at each: the
    sweep's stop there and the hub marker as the camera sees it (noise as a stop's median:
    0.08 mm across, 0.3 mm in depth), each load with the holes' clearance drawn anew; and
    the true needle line at any counts (camera frame, mm)."""
    built = _built(seed)
    line = TrueNeedleLine(built.urdf_text)
    truth = MarkerModel(line.model, built.urdf_text)
    needle = SimNeedle(SimNeedleConfig(), np.random.default_rng(seed + 7))
    r_rc, t_rc = camera_pose(SimCameraConfig())
    zero = {0: 0.3, 1: -0.2, 2: 0.4, 3: 0.1}  # as _synthetic's
    pitch = {c: float(np.mean(built.pitch_scale[c])) for c in range(4)}

    def joints(counts: dict[int, int]) -> dict[str, float]:
        return {
            s.joint: s.sign * s.step * pitch[c] * (counts[c] - zero[c])
            for c, s in fit.steps.channels.items()
        }

    def camera_mm(p_m: np.ndarray) -> np.ndarray:
        return np.asarray(((p_m - t_rc) @ r_rc) * 1000.0)

    def true_line_mm(counts: dict[int, int]) -> tuple[np.ndarray, np.ndarray]:
        top, bottom, _passive = line.settle(joints(counts), {})
        return camera_mm(top), camera_mm(bottom)

    poses = []
    for i in range(n):
        counts = {c: int(rng.uniform(-0.45, 0.45) * HALF[c]) for c in range(4)}
        top, bottom, passive = line.settle(joints(counts), {})
        held = needle.load(top, bottom, 0.12, 0.0)
        settled = {**joints(counts), **passive}
        roll = math.pi * (i % 2) if reversed_half else 0.0
        play, q0, per_m = line.needle_joints(settled, held.top_m, held.axis, roll)
        hub = []
        for push in (0.07, 0.12):
            at = {**settled, **play, "Joint_4_1": q0 + per_m * push}
            seen = camera_mm(truth.centres_m(at)["Joint_4_1"])
            hub.append(seen + rng.normal(0.0, [0.08, 0.08, 0.3]))
        poses.append(NeedlePose(Stop(counts, {}), hub, roll))
    return poses, true_line_mm


def _settled(robot: RobotModel, joints: dict[str, float]) -> dict[str, float]:
    f = free_joints(robot)
    names = ("top_guide", "bottom_guide", "needle_tip_1", "needle_tip_2")
    fids = [robot.model.getFrameId(n) for n in names]
    q = robot.q_from_joints(joints)
    q[f.index_q] = settle_needle(robot.model, robot.new_data(), q, f.index_q, f.lo, f.hi, fids)
    return robot.joints_from_q(q)


def _host_line_mm(robot: RobotModel, joints: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """The guide holes (robot frame, m) a model holds at ``joints``: passive joints settled."""
    pts = robot.needle_points_m(robot.q_from_joints(_settled(robot, joints)))
    return pts["top_guide"], pts["bottom_guide"]


def _miss_mm(line: tuple[np.ndarray, np.ndarray], truth: tuple[np.ndarray, np.ndarray]) -> float:
    """How far ``line`` passes from the true line 180 mm down the needle from the top hole
    (~80 mm below the skin), across it (mm)."""
    (top, bottom), (t_top, t_bottom) = line, truth
    u, t_u = (
        (bottom - top) / np.linalg.norm(bottom - top),
        (t_bottom - t_top) / np.linalg.norm(t_bottom - t_top),
    )
    w = (top + 180.0 * u) - (t_top + 180.0 * t_u)
    return float(np.linalg.norm(w - (w @ t_u) * t_u))


def _line_misses_mm(seed: int, poses_n: int, reversed_half: bool) -> tuple[float, float]:
    """The needle line's mean miss 180 mm down the needle (camera frame, mm) on 20 fresh
    poses of robot ``seed``: as the sweep leaves it, and with the needle line fitted from
    ``poses_n`` poses with a needle held."""
    robot, steps, stops, _true, _pitch = _synthetic(seed, 0.05)
    fit = IdentificationFit(robot, steps, 0.4, free_scale=False)
    r = fit.fit(stops, max_residual_mm=0.5)
    rng = np.random.default_rng(40)
    poses, true_line_mm = _needle_poses(seed, fit, poses_n, rng, reversed_half)
    line = NeedleLineFit(fit, r.x, guide_sigma_mm=0.5, hub_sigma_mm=0.4).fit(poses, 1.0)
    assert line.poses == poses_n and line.readings == 2 * poses_n
    # The holes' clearance (0.25 mm each, drawn anew each load) swings the hub's path by a
    # few tenths of a mm; the noise adds its own.
    assert line.residual_rms_mm < 1.0
    swept = Identification(
        version=1,
        urdf_sha256="",
        markers={
            n: MarkerFix(_xyz(r.offsets_mm[n]), _xyz(r.offsets_std_mm[n])) for n in r.offsets_mm
        },
        pitch={j: PitchFix(r.pitch_scale[j], r.pitch_std[j]) for j in r.pitch_scale},
        length_reference="test",
        origins={
            j: OriginFix(_xyz(v), (0.0, 0.0, 0.0), _xyz(r.origin_shifts_mm.get(j, np.zeros(3))))
            for j, v in r.origin_rotations_rad.items()
        },
    )
    fix = NeedleLineFix(
        _xyz(line.top_mm),
        _xyz(line.top_std_mm),
        _xyz(line.bottom_mm),
        _xyz(line.bottom_std_mm),
        line.turn_rad,
        line.turn_std_rad,
    )
    models = (
        robot.identified(swept),
        robot.identified(dataclasses.replace(swept, needle_line=fix)),
    )
    errors: list[list[float]] = [[], []]
    for _ in range(20):
        counts = {c: int(rng.uniform(-0.45, 0.45) * HALF[c]) for c in range(4)}
        host = {
            s.joint: s.sign * s.step * r.pitch_scale[s.joint] * (counts[c] - r.zero_counts[c])
            for c, s in steps.channels.items()
        }
        for k, model in enumerate(models):
            top, bottom = _host_line_mm(model, host)
            seen = (fit.to_camera_mm(r.x, top), fit.to_camera_mm(r.x, bottom))
            errors[k].append(_miss_mm(seen, true_line_mm(counts)))
    return float(np.mean(errors[0])), float(np.mean(errors[1]))


def test_the_needle_hub_identifies_where_the_needle_lies() -> None:
    """The sweep cannot see where the guide holes sit on their carriages (no marker rides
    one): the needle line it gives misses the as-built robot's by a millimetre or more deep
    in the patient. Sixteen poses with a needle held and pushed to two depths (the hub
    marker seen, each load with the holes' clearance drawn anew) make the line good to a
    fraction of that, and the identified model holds it, where every other pose holds the
    needle the other way round. Held the same way each time, the hub's offset on the needle
    passes for the top hole's where their priors split it badly (seed 3: no better).
    Compared where the camera sees them: the robot frame itself is the sweep's (its base
    carries one marker), which no needle fixes."""
    same = [_line_misses_mm(seed, 16, False) for seed in (2, 3)]
    reversed_half = [_line_misses_mm(seed, 16, True) for seed in (2, 3)]
    print(
        "same way", np.round(same, 2).tolist(), "half reversed", np.round(reversed_half, 2).tolist()
    )
    for before, after in reversed_half:
        assert before > 0.8
        assert after < 0.6 * before
    assert max(a for _b, a in reversed_half) < 0.6 < max(a for _b, a in same)


def _xyz(v: Sequence[float]) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _ident(sha: str) -> Identification:
    return Identification(
        version=3,
        urdf_sha256=sha,
        markers={"Joint_1_1": MarkerFix((0.31, -0.12, 0.05), (0.03, 0.03, 0.08))},
        pitch={"Joint_1_1": PitchFix(1.0083, 0.0004)},
        length_reference="test",
    )


def test_the_file_is_tied_to_its_urdf_and_changes_the_model(tmp_path: Path) -> None:
    path = tmp_path / "ident.json"
    _ident(urdf_sha256(DEFAULT_URDF)).save(path)
    loaded = Identification.load(path, DEFAULT_URDF)
    assert loaded.pitch["Joint_1_1"].scale == 1.0083 and loaded.version == 3
    other = tmp_path / "other.urdf"
    other.write_text(DEFAULT_URDF.read_text().replace("<robot", "<!-- changed -->\n<robot", 1))
    with pytest.raises(IdentificationFileError, match="made for another URDF"):
        Identification.load(path, other)
    data = json.loads(path.read_text())
    data["pitch_scale"]["Joint_1_1"]["scale"] = 1.7
    path.write_text(json.dumps(data))
    with pytest.raises(IdentificationFileError, match="implausible"):
        Identification.load(path, DEFAULT_URDF)
    _ident(urdf_sha256(DEFAULT_URDF)).save(path)
    # Loaded at start: the steps of both coupled motors and the marker's place change.
    cfg = KinematicsConfig(urdf_path=str(DEFAULT_URDF), identification_path=str(path))
    kin = Kinematics(cfg)
    kin.build()
    assert kin.identification is not None and kin.steps is not None and kin.model is not None
    ch = kin.steps.joint_channels["Joint_1_1"][0]
    assert kin.steps.channels[ch].step == pytest.approx(0.000625 * 1.0083)
    assert with_identified_steps(KinematicsConfig(), loaded).motors[1].step_mm == pytest.approx(
        0.625 * 1.0083
    )
    plain = MarkerModel.from_robot_model(RobotModel.load()).centres_m({})["Joint_1_1"]
    moved = MarkerModel.from_robot_model(kin.model).centres_m({})["Joint_1_1"]
    assert np.allclose(
        (moved - plain) * 1000.0, (0.31, -0.12, 0.05), atol=1e-9
    )  # marker frame = link axes
    assert MarkerModel.from_robot_model(kin.model).position_sigma_mm["Joint_1_1"] == pytest.approx(
        np.sqrt((0.03**2 * 2 + 0.08**2) / 3)
    )
    # No residuals in the file (one written before they were kept): none assumed.
    assert MarkerModel.from_robot_model(kin.model).residual_sigma_mm == {}
    # With the fit's residual RMS (3D), each marker's per axis: what a count-to-camera check
    # allows on this robot (vision.measure's drift_sigma).
    fitted = dataclasses.replace(
        _ident(urdf_sha256(DEFAULT_URDF)), fit={"per_marker_rms_mm": {"Joint_1_1": 0.09}}
    )
    assert MarkerModel.from_robot_model(
        RobotModel.load().identified(fitted)
    ).residual_sigma_mm == pytest.approx({"Joint_1_1": 0.09 / np.sqrt(3.0)})
    # A missing file: not identified yet, the URDF as given.
    none = Kinematics(
        KinematicsConfig(
            urdf_path=str(DEFAULT_URDF), identification_path=str(tmp_path / "none.json")
        )
    )
    none.build()
    assert none.identification is None


def test_a_lost_step_is_found_and_fitted_around() -> None:
    robot, steps, stops, _true, pitch = _synthetic(5, 0.05)
    # Channel 3 (the middle joint) loses a step on the way to stop 20: from there the MCU
    # counts one step more than the rack went. Readings: the true joint, 0.1 step of error.
    spec = steps.channels[3]
    lost = [
        Stop({**s.counts, 3: s.counts[3] + (1 if k >= 20 else 0)}, s.points_mm)
        for k, s in enumerate(stops)
    ]
    rng = np.random.default_rng(2)
    readings = []
    for s in stops:
        joints = {
            sp.joint: sp.sign * sp.step * pitch[c] * (s.counts[c] - (0.3, -0.2, 0.4, 0.1)[c])
            for c, sp in steps.channels.items()
        }
        readings.append({j: v + rng.normal(0, 0.02) * spec.step for j, v in joints.items()})
    segmented, losses = find_lost_steps(lost, readings, steps)
    assert [(x["joint"], x["at_stop"]) for x in losses] == [("Joint_3_1", 20)]
    assert abs(losses[0]["jump_steps"]) > 0.8  # type: ignore[arg-type]
    assert segmented[19].segment[3] == 0 and segmented[20].segment[3] == 1
    fit = IdentificationFit(robot, steps, 0.4, free_scale=False)
    r = fit.fit(segmented, max_residual_mm=0.5)
    assert r.residual_rms_mm < 0.3
    assert abs(r.pitch_scale["Joint_3_1"] / pitch[3] - 1.0) < 0.003
    # The lost step is the fitted zero's jump after it.
    names = fit.layout.names(fit.joint_of())
    assert r.x[names.index("Joint_3_1 zero after loss 1")] == pytest.approx(1.0, abs=0.15)


def test_a_step_lost_on_the_first_move_is_found_by_the_fit() -> None:
    # The rotation loses a step on the sweep's first move (to stop 1); its readings hid it
    # (no segment given). Alone at its zero, stop 0 would misfit every marker the platform
    # carries by ~0.8 mm; the fitted model's implied zero jumps there by a step.
    robot, steps, stops, _true, pitch = _synthetic(5, 0.05)
    lost = [
        Stop({**s.counts, 0: s.counts[0] + (1 if k >= 1 else 0)}, s.points_mm)
        for k, s in enumerate(stops)
    ]
    fit = IdentificationFit(robot, steps, 0.4, free_scale=False)
    plain = fit.fit(lost, math.inf)

    def stop_0_miss_mm(x: np.ndarray, stops: list[Stop]) -> float:
        """RMS over stop 0's markers of the fitted model's miss (3D)."""
        fit.use_segments(stops)
        pred = fit.predict_mm(x, stops[0])
        miss = [float(np.linalg.norm(p - stops[0].points_mm[n])) for n, p in pred.items()]
        return float(np.sqrt(np.mean(np.square(miss))))

    assert stop_0_miss_mm(plain.x, lost) > 0.5
    out = identify_in_process(SweepRequest(str(DEFAULT_URDF), steps, 0.4, False, lost, 0.5))
    r, names, segmented, found = out.result, out.names, out.stops, out.losses_by_fit
    assert [(x["channel"], x["at_stop"], x["found_by"]) for x in found] == [(0, 1, "the fit")]
    assert abs(found[0]["jump_steps"]) == pytest.approx(1.0, abs=0.15)  # type: ignore[arg-type]
    assert segmented[0].segment[0] == 0 and all(s.segment[0] == 1 for s in segmented[1:])
    assert stop_0_miss_mm(r.x, segmented) < 0.3  # the noise: 0.05 mm a side, 0.2 in depth
    assert r.residual_rms_mm < plain.residual_rms_mm
    assert abs(r.pitch_scale["Joint_0"] / pitch[0] - 1.0) < 0.003
    assert len(names) == len(r.x)
    # Where nothing was lost, the fit finds nothing.
    for seed in (1, 7):
        _robot, steps, clean, _t, _p = _synthetic(seed, 0.05)
        out = identify_in_process(SweepRequest(str(DEFAULT_URDF), steps, 0.4, False, clean, 0.5))
        assert out.losses_by_fit == []


def _readings(stops, steps, pitch, noise_steps, seed, drift=0.0):  # type: ignore[no-untyped-def]
    """Joint readings at each stop's counts: the true joint, Gaussian noise of
    ``noise_steps``, and a smooth nominal-model error of up to ``drift`` steps (a sine of
    the count, which the detector's quadratic does not fit exactly)."""
    rng = np.random.default_rng(seed)
    out = []
    for s in stops:
        row = {}
        for c, sp in steps.channels.items():
            n = s.counts[c] - (0.3, -0.2, 0.4, 0.1)[c]
            wobble = drift * np.sin(s.counts[c] / 40.0)
            row[sp.joint] = sp.sign * sp.step * (pitch[c] * n + wobble + rng.normal(0, noise_steps))
        out.append(row)
    return out


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_camera_noise_and_model_error_are_not_taken_for_lost_steps(seed: int) -> None:
    # A camera's joint reading scatters ~0.1 step and the nominal model errs smoothly by a
    # few tenths: neither is a lost step (the old two-reading test found ~10 a sweep).
    _robot, steps, stops, _true, pitch = _synthetic(seed, 0.05)
    readings = _readings(stops, steps, pitch, noise_steps=0.12, seed=seed, drift=0.4)
    _segmented, losses = find_lost_steps(stops, readings, steps)
    assert losses == []


def test_half_a_step_lost_by_one_motor_of_a_pair_is_found_in_noise() -> None:
    # One motor of channel 1's pair slips a step on the way to stop 10 (mid-sweep): from
    # there the joint sits half a step short of what the counts say.
    _robot, steps, stops, _true, pitch = _synthetic(6, 0.05)
    readings = _readings(stops, steps, pitch, noise_steps=0.08, seed=6, drift=0.3)
    spec = steps.channels[1]
    for row in readings[10:]:
        row[spec.joint] -= spec.sign * 0.5 * spec.step
    _segmented, losses = find_lost_steps(stops, readings, steps)
    assert [(x["channel"], x["at_stop"]) for x in losses] == [(1, 10)]
    assert losses[0]["jump_steps"] == pytest.approx(0.5, abs=0.15)


def test_a_needle_line_is_saved_loaded_checked_and_moves_the_holes(tmp_path: Path) -> None:
    path = tmp_path / "ident.json"
    fix = NeedleLineFix((0.3, -0.2, 0.0), (0.1,) * 3, (-0.4, 0.0, 0.1), (0.2,) * 3, 0.004, 0.001)
    ident = dataclasses.replace(_ident(urdf_sha256(DEFAULT_URDF)), needle_line=fix)
    ident.save(path)
    loaded = Identification.load(path, DEFAULT_URDF)
    assert loaded.needle_line == fix
    assert loaded.summary()["needle_line"] == {
        "top_hole_mm": [0.3, -0.2, 0.0],
        "bottom_hole_mm": [-0.4, 0.0, 0.1],
        "turn_deg": round(math.degrees(0.004), 4),
    }
    # The holes and the needle's slides through them move on their carriages; the markers
    # stay where they were.
    design = RobotModel.load()
    moved = design.identified(loaded)
    joints = {"Joint_1_1": 0.01, "Joint_1_2": -0.005, "Joint_3_1": 0.004}
    before = design.needle_points_m(design.q_from_joints(joints))
    after = moved.needle_points_m(moved.q_from_joints(joints))
    assert np.allclose((after["top_guide"] - before["top_guide"]) * 1e3, [0.3, -0.2, 0.0])
    assert np.allclose((after["bottom_guide"] - before["bottom_guide"]) * 1e3, [-0.4, 0.0, 0.1])
    tip_offset = after["needle_tip_1"] - after["top_guide"]
    assert tip_offset[1] / np.linalg.norm(tip_offset) == pytest.approx(math.sin(0.004), abs=1e-6)
    assert moved.marker_positions_m(joints)["Joint_3_1"] == pytest.approx(
        design.marker_positions_m(joints)["Joint_3_1"]
    )
    # A file without one (older, or no needle held) holds the URDF's holes.
    _ident(urdf_sha256(DEFAULT_URDF)).save(path)
    assert Identification.load(path, DEFAULT_URDF).needle_line is None
    # Implausible values are refused with the reason.
    for key, value in (("top_mm", [9.0, 0.0, 0.0]), ("turn_rad", 0.2), ("top_mm", [math.nan] * 3)):
        data = ident.to_dict()
        data["needle_line"][key] = value
        path.write_text(json.dumps(data))
        with pytest.raises(IdentificationFileError, match=r"implausible|malformed"):
            Identification.load(path, DEFAULT_URDF)


def test_the_held_line_keeps_an_identified_needles_lean(tmp_path: Path) -> None:
    """Guidance's line at the measured joints takes the plan's bottom slider and moves it as
    the middle one moved: solved anew by the closed form it would drop the lean of an
    identified needle (4 mrad here: the bottom hole 0.3 mm off the needle's line)."""
    path = tmp_path / "ident.json"
    fix = NeedleLineFix((0.2, -0.1, 0.0), (0.1,) * 3, (-0.3, 0.0, 0.0), (0.1,) * 3, 0.004, 0.001)
    dataclasses.replace(_ident(urdf_sha256(DEFAULT_URDF)), needle_line=fix).save(path)
    kin = Kinematics(KinematicsConfig(urdf_path=str(DEFAULT_URDF), identification_path=str(path)))
    kin.build()
    assert kin.model is not None
    line = NeedleLine(kin)
    actuated = {"Joint_0": 0.2, "Joint_1_1": 0.008, "Joint_1_2": -0.004, "Joint_3_1": 0.006}
    planned = _settled(kin.model, actuated)
    pts = kin.model.needle_points_m(kin.model.q_from_joints(planned))
    top, bottom = line.held_line_mm(actuated, planned)
    assert np.allclose(top, pts["top_guide"] * 1e3, atol=1e-9)
    assert np.allclose(bottom, pts["bottom_guide"] * 1e3, atol=1e-9)
    # The closed form's bottom slider misses the identified needle's line.
    rest = {j: v for j, v in planned.items() if j != "Joint_3_2"}
    closed = line.line_mm({**rest, **actuated})
    assert closed is not None and np.linalg.norm(closed[1] - bottom) > 0.2
    # Measured a step of the middle slider off the plan: the line it holds then, settled.
    moved = {**actuated, "Joint_3_1": actuated["Joint_3_1"] + 0.000625}
    held = line.held_line_mm(moved, planned)
    again = _settled(kin.model, {**planned, **moved})
    pts = kin.model.needle_points_m(kin.model.q_from_joints(again))
    assert np.allclose(held[0], pts["top_guide"] * 1e3, atol=1e-6)
    assert np.allclose(held[1], pts["bottom_guide"] * 1e3, atol=0.01)
